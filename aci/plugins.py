"""User classes named in a config as ``"module:Class"`` (bases, dynamics)."""

from __future__ import annotations

import importlib


def import_user_class(kind: str, *, error, noun: str, label: str, example: str):
    """The class ``Class`` of module ``module`` for ``kind = "module:Class"``.

    Raises ``error("kind", message)`` (the caller's config-error type, naming its field) when
    ``kind`` is malformed, the module cannot be imported (with the import's own error), or it
    has no such attribute. ``noun``/``label`` word the messages (``"user class"``/``"basis"``),
    ``example`` shows the form.
    """
    module_name, _, class_name = kind.partition(":")
    if not module_name or not class_name:
        raise error("kind", f"{kind!r}: a {noun} is given as 'module:Class', e.g. '{example}'")
    try:
        module = importlib.import_module(module_name)
    except Exception as err:  # any failure while importing user code is the config's problem
        raise error("kind", f"cannot import module {module_name!r} for the {label} {kind!r}: "
                            f"{type(err).__name__}: {err} (is it on PYTHONPATH?)") from None
    cls = getattr(module, class_name, None)
    if cls is None:
        raise error("kind", f"module {module_name!r} has no attribute {class_name!r}")
    return cls


class PythonObject:
    """A Python object given where a config takes a name (``dynamics.kind``, ``basis.kind``):
    an instance, a callable pair, or a class that ``config.yaml`` cannot name by ``module:Class``.

    It compares (and hashes) by the identity of the object, and copies as itself, so that a config
    holding it equals its copies (resume compares configs). ``config.yaml`` writes it as
    :meth:`marker`, which no config loads: a run of it continues only given the object again.
    """

    __slots__ = ("value",)

    def __init__(self, value):
        object.__setattr__(self, "value", value)

    def __eq__(self, other):
        return isinstance(other, PythonObject) and other.value is self.value

    def __hash__(self):
        return id(self.value)

    def __deepcopy__(self, memo):
        return self

    def __copy__(self):
        return self

    def description(self) -> str:
        """``Pendulum instance``, ``class __main__.Pendulum``, ``callable pair (drift, g)``."""
        value = self.value
        if isinstance(value, type):
            return f"class {value.__module__}.{value.__qualname__}"
        if isinstance(value, (tuple, list)):
            names = ", ".join(getattr(v, "__qualname__", type(v).__name__) for v in value)
            return f"callable pair ({names})"
        return f"{type(value).__name__} instance"

    def marker(self) -> str:
        """What ``config.yaml`` records: ``<not reloadable: Pendulum instance>``."""
        return f"{NOT_RELOADABLE}{self.description()}>"

    def __repr__(self):  # with the id: two instances of one class are two models
        return f"<{self.description()} at {id(self.value):#x}>"


NOT_RELOADABLE = "<not reloadable: "
"""The start of :meth:`PythonObject.marker`."""


def not_reloadable_message(kind: str) -> str:
    """The one error for a ``config.yaml`` whose ``kind`` is a :meth:`PythonObject.marker`."""
    return (f"{kind}: the run was configured with a Python object, which config.yaml cannot record; "
            f"give the config holding the object again, e.g. aci.run(cfg, RUN_DIR, resume=True), or "
            f"name an importable class as 'module:Class' (docs/extending.md#python-objects)")


def _importable_name(cls) -> str | None:
    """``"module:Class"`` of a class defined at module level of an importable module (not
    ``__main__``), which imports back to this very class; else None."""
    module, name = getattr(cls, "__module__", None), getattr(cls, "__qualname__", "")
    if not module or module == "__main__" or "<" in name or "." in name:
        return None
    try:
        found = getattr(importlib.import_module(module), name, None)
    except Exception:  # a module that does not import again is not a name to record
        return None
    return f"{module}:{name}" if found is cls else None


def _plain(value) -> bool:
    if value is None or isinstance(value, (str, bool, int, float)):
        return True
    if isinstance(value, (list, tuple)):
        return all(_plain(v) for v in value)
    if isinstance(value, dict):
        return all(_plain(v) for v in value.values())
    return False


def as_config_value(value):
    """A ``kind`` as the config keeps it: YAML data as given, an importable class as its
    ``"module:Class"`` name, any other Python object in a :class:`PythonObject`."""
    if isinstance(value, PythonObject) or _plain(value):
        return value
    if isinstance(value, type):
        name = _importable_name(value)
        if name is not None:
            return name
    return PythonObject(value)

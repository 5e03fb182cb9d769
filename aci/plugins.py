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

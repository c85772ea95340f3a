"""Cheap instances of the codec's and the model's frozen dataclasses.

A frozen dataclass's generated ``__init__`` stores each field with
``object.__setattr__`` (about 0.2 us a field).  The twin makes a few of them
for every robot command (the firmware's command history) and every plant
frame, the Motive reader one per body and frame; for a class whose ``__init__`` is exactly that (generated, every field
an init field with no ``default_factory``, no ``__post_init__``, no slots), an
instance made by filling ``__dict__`` in field order is the same value: the
same fields in the same order, ``==``, ``hash``, ``repr``, pickling,
``dataclasses.asdict``, and assignment still raises ``FrozenInstanceError``.
:func:`plain_fields` says whether a class is such a class; the makers that
use it fall back to the class itself when it is not; :func:`plain_maker`
is such a maker.
"""
from __future__ import annotations

import dataclasses


def plain_fields(cls) -> tuple[str, ...] | None:
    """The field names of ``cls`` if its instances may be made by filling
    ``__dict__`` (see the module docstring), else None."""
    params = getattr(cls, "__dataclass_params__", None)
    fields = getattr(cls, "__dataclass_fields__", None)
    if params is None or fields is None or not (params.frozen and params.init):
        return None
    init = cls.__dict__.get("__init__")
    code = getattr(init, "__code__", None)
    if code is None or code.co_filename != "<string>":          # not the generated __init__
        return None
    if hasattr(cls, "__post_init__") or "__slots__" in cls.__dict__:
        return None
    real = dataclasses.fields(cls)
    if len(real) != len(fields):                                   # a ClassVar or an InitVar
        return None
    if any(not f.init or f.default_factory is not dataclasses.MISSING for f in real):
        return None
    return tuple(f.name for f in real)


def plain_maker(cls):
    """A function ``make(*fields)`` (every field, positional, in field order)
    that returns what ``cls(*fields)`` returns, by filling ``__dict__`` where
    :func:`plain_fields` allows it; otherwise ``cls`` itself."""
    names = plain_fields(cls)
    if names is None or not all(n.isidentifier() and not n.startswith("_") for n in names):
        return cls
    args = ", ".join(names)
    body = "".join(f"    d[{n!r}] = {n}\n" for n in names)
    src = f"def make({args}):\n    o = _new(_cls)\n    d = o.__dict__\n{body}    return o\n"
    scope = {"_new": object.__new__, "_cls": cls}
    exec(src, scope)                 # the field names are the class's own identifiers
    make = scope["make"]
    make.__qualname__ = make.__name__ = f"make_{cls.__name__}"
    make.__doc__ = f"{cls.__name__}({args}), by filling __dict__ (hil.plain_values)"
    return make

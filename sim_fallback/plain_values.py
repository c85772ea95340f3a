"""Cheap instances of the codec's and the model's frozen dataclasses.

A frozen dataclass's generated ``__init__`` stores each field with
``object.__setattr__`` (about 0.2 us a field).  The twin makes a few of them
for every robot command (the firmware's command history) and every plant
frame; for a class whose ``__init__`` is exactly that (generated, every field
an init field with no ``default_factory``, no ``__post_init__``, no slots), an
instance made by filling ``__dict__`` in field order is the same value: the
same fields in the same order, ``==``, ``hash``, ``repr``, pickling,
``dataclasses.asdict``, and assignment still raises ``FrozenInstanceError``.
:func:`plain_fields` says whether a class is such a class; the makers that
use it fall back to the class itself when it is not.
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

"""Exceptions sent between processes: a worker sends an error's class, message and plain
attributes, and the server raises an instance of the same class.

Pickling the exception itself fails for classes whose ``__init__`` takes more than the
message (a :class:`service.problems.ServiceError`, say): unpickling calls ``__init__`` with
``args`` alone."""

from __future__ import annotations

import importlib
import pickle
from typing import Any

#: What crosses the pipe: (module, qualified class name, message, attributes).
ExceptionParts = tuple[str, str, str, dict[str, Any]]


def exception_parts(exc: BaseException) -> ExceptionParts:
    """What :func:`rebuilt_exception` needs to raise ``exc`` again in another process: its
    class, its message and its attributes that survive pickling (core and service errors keep
    plain data)."""
    kept = {}
    for key, value in vars(exc).items():
        if isinstance(value, dict):  # keep what pickles of a dict (a problem's extras)
            value = {k: v for k, v in value.items() if _pickles(v)}
        if _pickles(value):
            kept[key] = value
    return type(exc).__module__, type(exc).__qualname__, str(exc), kept


def _pickles(value: Any) -> bool:
    try:
        pickle.dumps(value)
    except Exception:  # noqa: BLE001 - whatever does not pickle stays behind
        return False
    return True


def rebuilt_exception(module: str, name: str, message: str,
                      attributes: dict[str, Any]) -> BaseException:
    """The worker's exception as an instance of its own class, made without calling its
    ``__init__`` (whose signature pickling cannot know), with the same message and
    attributes; a class that cannot be found becomes a RuntimeError with the message."""
    try:
        cls = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError):
        return RuntimeError(f"{name}: {message}")
    if not (isinstance(cls, type) and issubclass(cls, BaseException)):
        return RuntimeError(f"{name}: {message}")
    try:
        exc = cls.__new__(cls)
        BaseException.__init__(exc, message)
        exc.__dict__.update(attributes)
    except Exception:  # noqa: BLE001 - a class made only through its own constructor
        return RuntimeError(f"{name}: {message}")
    return exc

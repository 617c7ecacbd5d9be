"""Errors sent between processes (service.process_errors): the same class, message and
plain attributes on the other side; a class that cannot be rebuilt so is a RuntimeError
with the message, never a failure of its own."""

from __future__ import annotations

import pickle
import threading

import pytest
from pydantic import BaseModel, ValidationError

from core.estimate.tracks import TrackError
from service.problems import ServiceError
from service.process_errors import exception_parts, rebuilt_exception


def round_trip(exc: BaseException) -> BaseException:
    return rebuilt_exception(*pickle.loads(pickle.dumps(exception_parts(exc))))


def test_a_problem_comes_back_with_its_status_pointer_and_extras():
    err = ServiceError(413, "limit_exceeded", "Request exceeds a limit", "too many", "/pairs",
                       limit="pairs", maximum=1, actual=2)
    back = round_trip(err)
    assert isinstance(back, ServiceError)
    assert (back.status, back.code, back.detail, back.pointer, back.extra) == (
        err.status, err.code, err.detail, err.pointer, err.extra)


def test_a_core_error_comes_back_with_its_parameter():
    back = round_trip(TrackError("tracks[0]: bad", parameter="tracks[0]"))
    assert isinstance(back, TrackError) and back.parameter == "tracks[0]"
    assert str(back) == "tracks[0]: bad"


def test_what_does_not_pickle_stays_behind_and_the_rest_comes_back():
    err = ServiceError(422, "validation_error", "Invalid request", "bad", None,
                       limit="x", lock=threading.Lock())
    back = round_trip(err)
    assert back.extra == {"limit": "x"}


class _Model(BaseModel):
    n: int


def test_a_class_that_cannot_be_made_without_its_constructor_is_a_runtime_error():
    with pytest.raises(ValidationError) as raised:
        _Model(n="x")
    back = round_trip(raised.value)
    assert isinstance(back, RuntimeError) and "ValidationError" in str(back)

"""The one table from the pipeline's typed errors to HTTP statuses (``service.error_table``):
every error the pipeline raises has a status there (never the 500 of an unknown class),
its documented row says what the code does, and the in-process driver raises the client
error of that same status and code."""

from __future__ import annotations

import re

import pytest

import model.registration.errors as errors
from service import error_table
from service.client_errors import RequestError, ServerError
from service.error_table import STATUS, status_of
from service.local import client_error

KINDS = [getattr(errors, name) for name in errors.__all__]


def bare(cls: type[errors.RegistrationError]) -> errors.RegistrationError:
    """An instance of ``cls`` without its constructor's arguments (only its type matters here)."""
    exc = cls.__new__(cls)
    exc.message, exc.field = f"a {cls.__name__}", None
    return exc


def documented_rows() -> dict[str, tuple[int, str]]:
    """class name -> (status, code) from the module docstring's table."""
    rows = re.findall(r"^\| ``(\w+)``[^|]*\| (\d{3}) \| ``(\w+)``", error_table.__doc__ or "", re.M)
    return {name: (int(status), code) for name, status, code in rows}


def test_every_error_of_the_pipeline_is_a_registration_error_with_its_own_code():
    assert errors.RegistrationError in KINDS and len(KINDS) > 5
    for cls in KINDS:
        assert issubclass(cls, errors.RegistrationError), cls
        assert re.fullmatch(r"[a-z_]+", cls.code), cls
        if cls is not errors.RegistrationError:
            assert cls.code != errors.RegistrationError.code, f"{cls.__name__} has no code of its own"


@pytest.mark.parametrize("cls", [c for c in KINDS if c is not errors.RegistrationError], ids=lambda c: c.__name__)
def test_every_error_has_a_status_in_the_one_table(cls):
    status = status_of(bare(cls))
    assert status != 500, f"{cls.__name__} is not in service.error_table.STATUS (nor any class it derives from)"
    assert 400 <= status < 600


def test_an_error_outside_the_table_is_a_500():
    class Stray(errors.RegistrationError):
        code = "stray"

    assert status_of(bare(Stray)) == 500


def test_the_documented_table_is_the_table():
    rows = documented_rows()
    by_name = {cls.__name__: cls for cls in STATUS}
    assert set(by_name) <= set(rows), f"undocumented in service/error_table.py: {sorted(set(by_name) - set(rows))}"
    for name, (status, code) in rows.items():
        cls = getattr(errors, name)
        assert status_of(bare(cls)) == status, name
        assert cls.code == code, name


@pytest.mark.parametrize("cls", [c for c in KINDS if c is not errors.RegistrationError], ids=lambda c: c.__name__)
def test_the_in_process_driver_raises_the_client_error_of_that_status_and_code(cls):
    exc = bare(cls)
    exc.field = "source"
    err = client_error(exc)
    assert (err.status, err.code, err.field) == (status_of(exc), cls.code, "source")
    assert isinstance(err, RequestError if err.status < 500 else ServerError)

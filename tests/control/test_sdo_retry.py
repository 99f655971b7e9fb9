"""The one SDO retry policy (marmctl.control.sdo): what is tried again, how often, and
with which pauses (the calls are plain functions; no server)."""

from __future__ import annotations

from collections.abc import Callable

import pytest

from marmctl.control.sdo import (
    COMMAND_READ,
    NO_RETRY,
    PATIENT_READ,
    PATIENT_WRITE,
    SDO_TIMEOUT_ABORT,
    SdoRetry,
    format_value,
    with_retry,
)
from marmctl.errors import SdoAbortError

pytestmark = pytest.mark.timeout(30)

OBJECT_DOES_NOT_EXIST = 0x06020000


def failing(codes: list[int], value: str = "ok") -> tuple[list[int], Callable[[], str]]:
    """A call that aborts with each of ``codes`` in turn, then returns ``value``; and the
    list of the attempts it saw."""
    seen: list[int] = []

    def call() -> str:
        seen.append(len(seen))
        if len(seen) <= len(codes):
            raise SdoAbortError(codes[len(seen) - 1], "abort")
        return value

    return seen, call


def test_a_command_read_is_tried_once_more_after_a_device_timeout_only() -> None:
    seen, call = failing([SDO_TIMEOUT_ABORT])
    assert with_retry(call, COMMAND_READ) == "ok" and len(seen) == 2
    seen, call = failing([SDO_TIMEOUT_ABORT, SDO_TIMEOUT_ABORT])
    with pytest.raises(SdoAbortError) as info:
        with_retry(call, COMMAND_READ)
    assert info.value.code == SDO_TIMEOUT_ABORT and len(seen) == 2
    seen, call = failing([OBJECT_DOES_NOT_EXIST])  # the device's answer: at once
    with pytest.raises(SdoAbortError):
        with_retry(call, COMMAND_READ)
    assert len(seen) == 1


def test_a_patient_read_retries_any_abort_a_write_only_a_timeout() -> None:
    assert PATIENT_READ.retries(SdoAbortError(OBJECT_DOES_NOT_EXIST, ""), 0)
    assert not PATIENT_WRITE.retries(SdoAbortError(OBJECT_DOES_NOT_EXIST, ""), 0)
    assert PATIENT_WRITE.retries(SdoAbortError(SDO_TIMEOUT_ABORT, ""), 2)
    assert not PATIENT_WRITE.retries(SdoAbortError(SDO_TIMEOUT_ABORT, ""), 3)  # 4 in all
    assert [PATIENT_READ.pause(a) for a in range(3)] == pytest.approx([0.1, 0.3, 0.9])
    assert not NO_RETRY.retries(SdoAbortError(SDO_TIMEOUT_ABORT, ""), 0)


def test_the_last_abort_is_raised_after_every_attempt() -> None:
    quick = SdoRetry(attempts=3, any_abort=True)
    seen, call = failing([OBJECT_DOES_NOT_EXIST, SDO_TIMEOUT_ABORT, OBJECT_DOES_NOT_EXIST])
    with pytest.raises(SdoAbortError) as info:
        with_retry(call, quick)
    assert len(seen) == 3 and info.value.code == OBJECT_DOES_NOT_EXIST


def test_values_as_tables_show_them() -> None:
    assert format_value(None) == "—"
    assert format_value(True) == "true"
    assert format_value(0x1234, "UNSIGNED16") == "4660 (0x1234)"
    assert format_value(1.0 / 3.0, "REAL32") == "0.3333333"
    assert format_value(b"\x01\xff") == "01 ff"

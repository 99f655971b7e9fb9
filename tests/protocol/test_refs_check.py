"""The reference-record check of SET_MOTOR_REFS rejects NaN/±inf without a numpy warning.

``+inf + -inf`` is NaN, and numpy reports it as a RuntimeWarning ("invalid value
encountered in reduce"): a hostile datagram must be rejected quietly (and a test run with
``-W error`` must not turn the rejection into an exception).
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from marmctl.errors import RemoteProtocolError
from marmctl.protocol import messages as m
from marmctl.protocol.codec import Codec

IDS = (11, 12, 13)


def _records(column: str, values: list[float]) -> np.ndarray:
    return m.make_records(m.MOTOR_REF_DTYPE, len(values), motor_id=IDS[:len(values)],
                          control_mode=m.ControlMode.POSITION, **{column: values})


CASES = [
    ("position_ref_rad", [np.inf, -np.inf]),
    ("position_ref_rad", [-np.inf, np.inf, 0.0]),
    ("velocity_ref_rad_s", [np.inf, -np.inf]),
    ("torque_ref_Nm", [np.nan, np.inf, -np.inf]),
    ("aux_value", [np.inf, -np.inf]),
    ("position_ref_rad", [np.inf]),
    ("position_ref_rad", [np.nan]),
]


@pytest.mark.filterwarnings("error")
@pytest.mark.parametrize(("column", "values"), CASES)
def test_non_finite_references_are_rejected_without_a_warning(column: str,
                                                              values: list[float]) -> None:
    rec = _records(column, values)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert m._check_refs(rec) == "NaN or infinite reference, gain or aux_value"


@pytest.mark.filterwarnings("error")
def test_gains_with_both_infinities_are_rejected_without_a_warning() -> None:
    rec = _records("position_ref_rad", [0.0, 0.0])
    rec["gains"][0] = (np.inf, -np.inf, 0.0, 0.0, 0.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert m._check_refs(rec) is not None


@pytest.mark.filterwarnings("error")
def test_decoding_such_a_datagram_rejects_it_quietly() -> None:
    """Through the codec, as the server sees it: a bad_value rejection, no warning."""
    rec = _records("position_ref_rad", [np.inf, -np.inf])
    body = m.SetMotorRefs(m.RefFlag.MULTI_REF, rec)
    data = Codec().encode(body, seq=3, session_id=7, timestamp_s=1.0)  # no validation
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(RemoteProtocolError) as info:
            Codec().decode(data)
    assert info.value.category == "bad_value"
    assert "NaN or infinite" in info.value.detail


@pytest.mark.filterwarnings("error")
def test_large_finite_values_still_pass() -> None:
    rec = _records("position_ref_rad", [3.0e38, 3.0e38, -3.0e38])
    assert m._check_refs(rec) is None

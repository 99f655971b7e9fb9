"""The envelope codec: round-trips of every message type, rejection of malformed input
(counted, never an exception other than RemoteProtocolError), the authentication hook."""

from __future__ import annotations

import contextlib
import hashlib
import hmac
import math
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from marmctl.errors import MessageError, RemoteProtocolError
from marmctl.protocol import messages as m
from marmctl.protocol.codec import (
    DECODE_CATEGORIES,
    Codec,
    DecodeStats,
    Limits,
    NullAuthenticator,
    RejectCategory,
)
from marmctl.protocol.messages import ControlMode, MessageType, RefFlag, Status
from marmctl.protocol.states import ServerState

IDS = (11, 12, 13, 14, 15, 16, 21, 22, 23, 24, 25, 26, 31, 32, 33, 34, 35, 36)


def _refs(flags: RefFlag = RefFlag.MULTI_REF) -> m.SetMotorRefs:
    return m.SetMotorRefs(flags, m.make_records(
        m.MOTOR_REF_DTYPE, 18, motor_id=IDS, control_mode=ControlMode.IMPEDANCE,
        position_ref_rad=np.linspace(-1, 1, 18), velocity_ref_rad_s=0.1, torque_ref_Nm=-2.5,
        gains=(1000, 10, 1.0, 0.7, 0.007), aux_op=m.AuxOp.LED_ON, aux_index=3, aux_value=1.5))


def _motor_status() -> m.MotorStatus:
    rec = m.make_records(m.MOTOR_STATUS_DTYPE, 18, motor_id=IDS, statusword=0x0237,
                         fault_bits=m.FaultBits.TEMPERATURE_WARNING,
                         cia402_state=m.Cia402State.OPERATION_ENABLED,
                         control_mode=ControlMode.POSITION, brake_status=m.BrakeStatus.RELEASED,
                         link_position_rad=np.arange(18) * 0.1, motor_temperature_degC=np.nan)
    return m.MotorStatus(123456, rec)


_STATUS = m.ServerStatus(ServerState.MOTORS_CONTROLLED, 41, 0.002, 3, 1000, 12.5, 0.002001,
                         100, 900, 2, 0, 0, 1)
_SDO_RESULTS = (m.SdoResult(11, "Statusword", 0x6041, 0, 0x237, 0, ""),
                m.SdoResult(11, "gains.gain_1", 0x2002, 1, 200.0, 0, ""),
                m.SdoResult(11, "0x1008", 0x1008, 0, "MARM joint drive", 0, ""),
                m.SdoResult(11, "user_data.octets_value", 0x2030, 13, b"\x00\x01", 0, ""),
                m.SdoResult(11, "user_data.bool_value", 0x2030, 1, True, 0, ""),
                m.SdoResult(12, "nope", 0, 0, None, 0x06020000, "Object does not exist"))

#: one representative body per message type (and several replies)
SAMPLES: list[Any] = [
    m.Connect(0.004, "pytest", "0.1.0", m.Role.CONTROLLER),
    m.Disconnect(),
    m.QuitServer(),
    m.Ping(),
    m.GetServerStatus(),
    m.SetPeriod(1 / 225),
    m.GetSlavesDescription(),
    m.StartMotors(tuple(m.MotorStart(i, ControlMode.POSITION, (200, 0, 10, 0, 0))
                        for i in IDS)),
    m.StopMotors(),
    m.ReleaseBrakes((11, 12)),
    m.EngageBrakes((11, 12)),
    m.SetGains((m.MotorGains(11, (100.0, 0.0, 5.0, 0.0, 0.0)),)),
    _refs(),
    _refs(RefFlag.LAST_REF),
    m.SdoRead((m.SdoKey(11, "Statusword"), m.SdoKey(12, "0x2011:2"))),
    m.SdoWrite((m.SdoAssignment(11, "calibration.torque_sensor_gain", 1.05),
                m.SdoAssignment(11, "led", 1), m.SdoAssignment(11, "user_data.string_value",
                                                             "hello"))),
    m.SdoInfo(11),
    m.SetLeds((16, 26, 35), True),
    m.Reply(7, MessageType.CONNECT, Status.OK, "", ServerState.CONNECTED, (),
            m.ConnectReply(0xDEADBEEF, "marmctl 0.1.0", 1, m.Role.CONTROLLER, 0.004,
                           m.PERIOD_MIN_S, m.PERIOD_MAX_S, 0.1, True)),
    m.Reply(8, MessageType.START_MOTORS, Status.WRONG_STATE, "START_MOTORS not allowed",
            ServerState.CONNECTED, (ServerState.SLAVES_DESCRIBED, ServerState.MOTORS_STOPPED)),
    m.ResetFaults((16,)),
    m.Reply(9, MessageType.PING, Status.OK, "", ServerState.CONNECTED, (), m.PingReply(5.25)),
    m.Reply(10, MessageType.GET_SERVER_STATUS, Status.OK, "", ServerState.CONNECTED, (),
            _STATUS),
    m.Reply(11, MessageType.GET_SLAVES_DESCRIPTION, Status.OK, "",
            ServerState.SLAVES_DESCRIBED, (), m.SlavesDescription(
                (m.SlaveInfo(11, "drive", "arm1_joint1", 0, 0x4D41524D, 0x10402, 0x10000,
                             0x4D00000B),
                 m.SlaveInfo(40, m.DeviceClass.IMU, "base_imu", 21, 0x4D41524D, 0x30009,
                             0x10000, 0x4D000028)),
                m.stream_layouts())),
    m.Reply(12, MessageType.SDO_READ, Status.SDO_ABORT, "node 12 aborted",
            ServerState.CONNECTED, (), m.SdoReadReply(_SDO_RESULTS)),
    m.Reply(13, MessageType.SDO_WRITE, Status.OK, "", ServerState.CONNECTED, (),
            m.SdoWriteReply(_SDO_RESULTS[:2])),
    m.Reply(14, MessageType.SDO_INFO, Status.OK, "", ServerState.CONNECTED, (),
            m.SdoInfoReply(11, (
                m.SdoObjectInfo(0x2011, 2, "calibration.torque_sensor_gain", "REAL32", "rw",
                                0.5, 2.0, 1.0, False, True),
                m.SdoObjectInfo(0x6041, 0, "Statusword", "UNSIGNED16", "ro", None, None, 0x40,
                                True, False)))),
    m.Reply(15, MessageType.RELEASE_BRAKES, Status.TIMEOUT, "brake 11 not released",
            ServerState.MOTORS_STARTED),
    # (TAKEOVER here: the tests above index SAMPLES from both ends)
    m.InjectFault(23, m.FaultKind.NODE_LOST),
    m.InjectFault(12, m.FaultKind.OVER_TEMPERATURE, False, 60.0),
    m.InjectFault(0, m.FaultKind.ALL, True),
    m.Takeover(0.002, "gui", "0.1.0"),
    m.Reply(16, MessageType.TAKEOVER, Status.OK, "", ServerState.SLAVES_DESCRIBED, (),
            m.ConnectReply(0xC0FFEE, "marmctl 0.1.0", 1, m.Role.CONTROLLER, 0.002,
                           m.PERIOD_MIN_S, m.PERIOD_MAX_S, 0.1)),
    m.SafetyEvent(m.SafetyCause.CONTROL_TAKEN_OVER, m.SafetyAction.NONE,
                  ServerState.SLAVES_DESCRIBED, 0, 0, "control taken over by 'gui'", {}),
    _STATUS,
    _motor_status(),
    m.Ft6Status(5, m.make_records(m.FT6_DTYPE, 3, node_id=(17, 27, 37), force_z_N=-9.81,
                                  sample_counter=65535)),
    m.ImuStatus(5, m.make_records(m.IMU_DTYPE, 1, node_id=40, orientation_wxyz=(1, 0, 0, 0),
                                  acceleration_m_s2=(0, 0, 9.81))),
    m.PowerStatus(5, m.make_records(m.POWER_DTYPE, 1, node_id=41, battery_voltage_V=48.2)),
    m.SafetyEvent(m.SafetyCause.RATE_DEGRADED, m.SafetyAction.RECOVERY,
                  ServerState.MOTORS_STOPPED, 0, 0, "rolling mean 5.1 ms > 4.44 ms",
                  {"ref_period_mean_s": 0.0051, "limit_s": 0.00444}),
]


def enc(body: Any, codec: Codec | None = None, seq: int = 5, sid: int = 77) -> bytes:
    return (codec or Codec()).encode(body, seq=seq, session_id=sid, timestamp_s=12.5)


def test_samples_cover_every_message_type() -> None:
    assert {b.MSG_TYPE for b in SAMPLES} == set(MessageType)
    replied = {b.cmd for b in SAMPLES if isinstance(b, m.Reply) and b.data is not None}
    assert set(m.REPLY_DATA) <= replied


@pytest.mark.parametrize("body", SAMPLES, ids=lambda b: type(b).__name__)
def test_round_trip(body: Any) -> None:
    codec = Codec()
    data = enc(body, codec)
    assert data[:2] == b"\x97\x01" and data[-2:] == b"\xc4\x00"
    msg = codec.decode(data)
    assert msg.body == body and type(msg.body) is type(body)
    assert (msg.msg_type, msg.seq, msg.session_id, msg.timestamp_s, msg.version) == (
        body.MSG_TYPE, 5, 77, 12.5, 1)
    assert codec.stats.accepted == 1 and codec.stats.rejected == 0
    # the body validates as the receiver sees it
    assert codec.encode(body, seq=5, session_id=77, timestamp_s=12.5, validate=True) == data


def test_decoded_values_are_typed() -> None:
    msg = Codec().decode(enc(SAMPLES[7]))
    motor = msg.body.motors[0]
    assert isinstance(motor.control_mode, ControlMode) and isinstance(motor.gains, tuple)
    reply = Codec().decode(enc(SAMPLES[19])).body
    assert reply.allowed == (ServerState.SLAVES_DESCRIBED, ServerState.MOTORS_STOPPED)
    assert all(isinstance(s, ServerState) for s in reply.allowed)


def test_record_views() -> None:
    refs = _refs().refs()
    assert len(refs) == 18 and refs[0].motor_id == 11
    assert refs[0].control_mode == ControlMode.IMPEDANCE and refs[0].aux_op == m.AuxOp.LED_ON
    assert refs[0].gains == pytest.approx((1000, 10, 1.0, 0.7, 0.007))
    assert m.SetMotorRefs.build(RefFlag.MULTI_REF, refs) == _refs()
    motors = _motor_status().motors()
    assert motors[3].link_position_rad == pytest.approx(0.3)
    assert math.isnan(motors[0].motor_temperature_degC)  # NaN = not available in telemetry
    assert motors[0].fault_bits == m.FaultBits.TEMPERATURE_WARNING
    assert m.MotorStatus.build(123456, motors) == _motor_status()
    imu = SAMPLES[-3].sensors()[0]
    assert imu.orientation_wxyz == (1.0, 0.0, 0.0, 0.0)
    assert SAMPLES[-4].sensors()[2].node_id == 37
    assert SAMPLES[-2].boards()[0].battery_voltage_V == pytest.approx(48.2)
    with pytest.raises(ValueError):
        m.make_records(m.MOTOR_REF_DTYPE, 1, no_such_field=1)


def test_record_layouts_are_documented_sizes() -> None:
    sizes = {lay.msg_type: lay.record_size_bytes for lay in m.stream_layouts()}
    assert sizes == {MessageType.SET_MOTOR_REFS: 44, MessageType.MOTOR_STATUS: 56,
                     MessageType.FT6_STATUS: 32, MessageType.IMU_STATUS: 48,
                     MessageType.POWER_STATUS: 28}
    gains = next(f for f in m.stream_layouts()[0].fields if f.name == "gains")
    assert (gains.dtype, gains.offset_bytes, gains.count) == ("<f4", 16, 5)


def test_cia402_state_from_statusword() -> None:
    cases = {0x0000: m.Cia402State.NOT_READY_TO_SWITCH_ON, 0x0040: m.Cia402State.SWITCH_ON_DISABLED,
             0x0021: m.Cia402State.READY_TO_SWITCH_ON, 0x0023: m.Cia402State.SWITCHED_ON,
             0x0237: m.Cia402State.OPERATION_ENABLED, 0x0007: m.Cia402State.QUICK_STOP_ACTIVE,
             0x000F: m.Cia402State.FAULT_REACTION_ACTIVE, 0x0008: m.Cia402State.FAULT}
    for word, state in cases.items():
        assert m.Cia402State.from_statusword(word) == state


# --- malformed input ------------------------------------------------------------------


def _env(body: Any, msg_type: int = MessageType.SET_PERIOD, *, version: int = 1,
         seq: Any = 9, ts: Any = 1.0, sid: Any = 77, tag: Any = b"") -> bytes:
    return msgpack.packb([version, msg_type, seq, ts, sid, body, tag], use_bin_type=True)


def _bad_refs(**change: Any) -> bytes:
    rec = _refs().records.copy()
    for k, v in change.items():
        rec[k][0] = v
    return _env({"flags": 1, "records": rec.tobytes()}, MessageType.SET_MOTOR_REFS)


_NESTED = {"period_s": 0.004}
for _ in range(20):
    _NESTED = {"x": [_NESTED]}

MALFORMED: dict[str, tuple[bytes, RejectCategory]] = {
    "not msgpack": (b"\xc1\xc1\xc1", RejectCategory.NOT_MSGPACK),
    "empty": (b"", RejectCategory.NOT_MSGPACK),
    "truncated": (_env({"period_s": 0.004})[:-3], RejectCategory.NOT_MSGPACK),
    "trailing bytes": (_env({"period_s": 0.004}) + b"\x00", RejectCategory.NOT_MSGPACK),
    "bad utf-8": (b"\x97\x01\x06\x09\xcb" + b"\x00" * 8 + b"\x4d\x81\xa2\xff\xfe\xc0\xc4\x00",
                  RejectCategory.NOT_MSGPACK),
    "not an array": (msgpack.packb({"v": 1}), RejectCategory.BAD_ENVELOPE),
    "short envelope": (msgpack.packb([1, 6, 9]), RejectCategory.BAD_ENVELOPE),
    "wrong version": (_env({"period_s": 0.004}, version=2), RejectCategory.BAD_VERSION),
    "unknown type": (_env({}, 0x3E), RejectCategory.UNKNOWN_TYPE),
    "seq zero": (_env({"period_s": 0.004}, seq=0), RejectCategory.BAD_ENVELOPE),
    "seq float": (_env({"period_s": 0.004}, seq=1.0), RejectCategory.BAD_ENVELOPE),
    "seq too big": (_env({"period_s": 0.004}, seq=2**32), RejectCategory.BAD_ENVELOPE),
    "negative session": (_env({"period_s": 0.004}, sid=-1), RejectCategory.BAD_ENVELOPE),
    "timestamp nan": (_env({"period_s": 0.004}, ts=math.nan), RejectCategory.BAD_ENVELOPE),
    "timestamp str": (_env({"period_s": 0.004}, ts="now"), RejectCategory.BAD_ENVELOPE),
    "tag not bin": (_env({"period_s": 0.004}, tag="x"), RejectCategory.BAD_ENVELOPE),
    "tag with null auth": (_env({"period_s": 0.004}, tag=b"1234"), RejectCategory.BAD_AUTH),
    "body not a map": (_env([0.004]), RejectCategory.BAD_ENVELOPE),
    "missing field": (_env({}), RejectCategory.MISSING_FIELD),
    "extra field": (_env({"period_s": 0.004, "x": 1}), RejectCategory.EXTRA_FIELD),
    "wrong type": (_env({"period_s": "4 ms"}), RejectCategory.WRONG_TYPE),
    "bool for float": (_env({"period_s": True}), RejectCategory.WRONG_TYPE),
    "nan period": (_env({"period_s": math.nan}), RejectCategory.BAD_VALUE),
    "inf period": (_env({"period_s": math.inf}), RejectCategory.BAD_VALUE),
    "negative period": (_env({"period_s": -0.004}), RejectCategory.BAD_VALUE),
    "inf gain": (_env({"motors": [{"motor_id": 11, "control_mode": 0x3B,
                                   "gains": [math.inf, 0, 0, 0, 0]}]}, MessageType.START_MOTORS),
                 RejectCategory.BAD_VALUE),
    "four gains": (_env({"motors": [{"motor_id": 11, "control_mode": 0x3B,
                                     "gains": [1, 0, 0, 0]}]}, MessageType.START_MOTORS),
                   RejectCategory.BAD_VALUE),
    "unknown mode": (_env({"motors": [{"motor_id": 11, "control_mode": 0x42,
                                       "gains": [1, 0, 0, 0, 0]}]}, MessageType.START_MOTORS),
                     RejectCategory.BAD_VALUE),
    "motor id 0": (_env({"motor_ids": [0]}, MessageType.STOP_MOTORS), RejectCategory.BAD_VALUE),
    "repeated ids": (_env({"motor_ids": [11, 11]}, MessageType.STOP_MOTORS),
                     RejectCategory.BAD_VALUE),
    "bool for int": (_env({"node_id": True}, MessageType.SDO_INFO), RejectCategory.WRONG_TYPE),
    "ext value": (_env({"node_id": msgpack.ExtType(1, b"x")}, MessageType.SDO_INFO),
                  RejectCategory.WRONG_TYPE),
    "nan sdo write": (_env({"items": [{"node_id": 11, "obj": "x", "value": math.nan,
                                  "data_type": ""}]},
                           MessageType.SDO_WRITE), RejectCategory.BAD_VALUE),
    "empty sdo name": (_env({"items": [{"node_id": 11, "obj": "", "data_type": ""}]},
                            MessageType.SDO_READ),
                       RejectCategory.BAD_VALUE),
    "bytes map key": (msgpack.packb([1, 6, 9, 1.0, 77, {b"period_s": 0.004}, b""],
                                    use_bin_type=True), RejectCategory.MISSING_FIELD),
    "refs both flags": (_env({"flags": 3, "records": _refs().records.tobytes()},
                             MessageType.SET_MOTOR_REFS), RejectCategory.BAD_VALUE),
    "refs no records": (_env({"flags": 1, "records": b""}, MessageType.SET_MOTOR_REFS),
                        RejectCategory.BAD_VALUE),
    "refs partial record": (_env({"flags": 1, "records": b"\x00" * 45},
                                 MessageType.SET_MOTOR_REFS), RejectCategory.BAD_VALUE),
    "refs records as list": (_env({"flags": 1, "records": [1, 2]}, MessageType.SET_MOTOR_REFS),
                             RejectCategory.WRONG_TYPE),
    "refs nan position": (_bad_refs(position_ref_rad=math.nan), RejectCategory.BAD_VALUE),
    "refs inf gain": (_bad_refs(gains=math.inf), RejectCategory.BAD_VALUE),
    "refs inf aux value": (_bad_refs(aux_value=-math.inf), RejectCategory.BAD_VALUE),
    "refs unknown mode": (_bad_refs(control_mode=0x12), RejectCategory.BAD_VALUE),
    "refs unknown aux": (_bad_refs(aux_op=9), RejectCategory.BAD_VALUE),
    "refs duplicate id": (_bad_refs(motor_id=12), RejectCategory.BAD_VALUE),
    "refs id 200": (_bad_refs(motor_id=200), RejectCategory.BAD_VALUE),
    "status bad brake": (_env({"cycle": 1, "records": m.make_records(
        m.MOTOR_STATUS_DTYPE, 1, motor_id=11, brake_status=7).tobytes()},
        MessageType.MOTOR_STATUS), RejectCategory.BAD_VALUE),
    "reply data for nack": (_env({"re": 1, "cmd": 4, "status": 1, "reason": "", "state": 1,
                                  "allowed": [], "data": {"server_time_s": 1.0}},
                                 MessageType.REPLY), RejectCategory.BAD_VALUE),
    "reply to a stream": (_env({"re": 1, "cmd": 0x81, "status": 0, "reason": "", "state": 1,
                                "allowed": [], "data": None}, MessageType.REPLY),
                          RejectCategory.BAD_VALUE),
    "reply bad data": (_env({"re": 1, "cmd": 4, "status": 0, "reason": "", "state": 1,
                             "allowed": [], "data": {"server_time_s": "x"}},
                            MessageType.REPLY), RejectCategory.WRONG_TYPE),
    "figures nan": (_env({"cause": 1, "action": 0, "state": 4, "node_id": 0, "emcy_code": 0,
                          "detail": "", "figures": {"x": math.nan}, "arm": 0,
                          "motor_ids": []}, MessageType.SAFETY_EVENT),
                    RejectCategory.BAD_VALUE),
    "long string": (_env({"period_s": 0.004, "client_name": "x" * 65, "client_version": "",
                          "role": 0}, MessageType.CONNECT), RejectCategory.BAD_VALUE),
    "oversize string": (_env({"period_s": "x" * 5000}), RejectCategory.TOO_LARGE),
    "oversize bin": (_env({"period_s": b"x" * 20000}), RejectCategory.TOO_LARGE),
    "oversize array": (_env({"period_s": list(range(2000))}), RejectCategory.TOO_LARGE),
    "oversize map": (_env({f"k{i}": i for i in range(100)}), RejectCategory.TOO_LARGE),
    "oversize datagram": (b"\x00" * 70000, RejectCategory.TOO_LARGE),
    "huge declared array": (b"\xdd\xff\xff\xff\xff", RejectCategory.TOO_LARGE),
    "too deep": (_env(_NESTED), RejectCategory.TOO_DEEP),
    "msgpack stack": (b"\x91" * 5000 + b"\xc0", RejectCategory.TOO_DEEP),
}


@pytest.mark.parametrize("name", list(MALFORMED))
def test_malformed_input_is_rejected_and_counted(name: str) -> None:
    data, category = MALFORMED[name]
    codec = Codec()
    with pytest.raises(RemoteProtocolError) as info:
        codec.decode(data)
    assert info.value.category == category, info.value
    assert codec.stats.counts[category] == 1 and codec.stats.rejected == 1
    assert codec.stats.accepted == 0 and codec.stats.decode_errors == 1
    assert str(info.value)  # a readable message


def test_rejection_names_the_field() -> None:
    with pytest.raises(RemoteProtocolError) as info:
        Codec().decode(MALFORMED["inf gain"][0])
    assert "START_MOTORS body.motors[0].gains[0]: must be finite" in str(info.value)
    assert info.value.seq == 9 and info.value.msg_type == MessageType.START_MOTORS


def test_stats_as_dict() -> None:
    stats = DecodeStats()
    codec = Codec(stats=stats)
    for data, _ in list(MALFORMED.values())[:5]:
        with pytest.raises(RemoteProtocolError):
            codec.decode(data)
    codec.decode(enc(m.Ping()))
    d = stats.as_dict()
    assert d["accepted"] == 1 and d["not_msgpack"] == 5 and sum(d.values()) == 6
    assert RejectCategory.DUPLICATE not in DECODE_CATEGORIES


def test_encode_refuses_what_the_receiver_would_reject() -> None:
    codec = Codec()
    with pytest.raises(MessageError):
        codec.encode(m.SetPeriod(math.nan), seq=1, session_id=0, timestamp_s=0, validate=True)
    with pytest.raises(MessageError):
        codec.encode(m.Ping(), seq=0, session_id=0, timestamp_s=0)
    with pytest.raises(MessageError):  # wrong record dtype is always refused
        codec.encode(m.SetMotorRefs(RefFlag.MULTI_REF, np.zeros(3)), seq=1, session_id=0,
                     timestamp_s=0)


def test_numpy_and_enum_values_are_normalised() -> None:
    body = m.StopMotors((np.uint16(11), m.ControlMode.POSITION))  # type: ignore[arg-type]
    msg = Codec().decode(Codec().encode(body, seq=1, session_id=0, timestamp_s=0))
    assert msg.body.motor_ids == (11, 0x3B)


# --- authentication hook -------------------------------------------------------------


class Hmac:
    """What a later issue plugs in: a truncated HMAC-SHA256."""

    def __init__(self, key: bytes) -> None:
        self.key = key

    def sign(self, data: bytes) -> bytes:
        return hmac.new(self.key, data, hashlib.sha256).digest()[:16]

    def verify(self, data: bytes, tag: bytes) -> bool:
        return hmac.compare_digest(self.sign(data), tag)


def test_authenticator_hook_signs_and_verifies() -> None:
    a, b = Codec(Hmac(b"k1")), Codec(Hmac(b"k1"))
    data = a.encode(m.Ping(), seq=3, session_id=9, timestamp_s=1.0)
    assert data[-18:-16] == b"\xc4\x10"
    assert b.decode(data).tag == data[-16:]
    tampered = bytearray(data)
    tampered[3] ^= 0x01  # the seq
    for bad, codec in ((bytes(tampered), b), (data, Codec(Hmac(b"k2"))), (data, Codec()),
                       (Codec().encode(m.Ping(), seq=3, session_id=9, timestamp_s=1), b)):
        with pytest.raises(RemoteProtocolError) as info:
            codec.decode(bad)
        assert info.value.category in (RejectCategory.BAD_AUTH, RejectCategory.BAD_ENVELOPE)
    assert NullAuthenticator().sign(b"x") == b"" and NullAuthenticator().verify(b"x", b"")


def test_tag_must_be_the_last_element_as_bin8() -> None:
    body = msgpack.packb([1, 4, 3, 1.0, 9, {}], use_bin_type=True)
    data = b"\x97" + body[1:] + b"\xc5\x00\x00"  # bin 16 of length 0
    with pytest.raises(RemoteProtocolError) as info:
        Codec().decode(data)
    assert info.value.category == RejectCategory.BAD_ENVELOPE


# --- property tests ------------------------------------------------------------------


@settings(max_examples=1500, deadline=None)
@given(st.binary(max_size=300))
def test_arbitrary_bytes_only_raise_remote_protocol_error(data: bytes) -> None:
    codec = Codec()
    try:
        codec.decode(data)
    except RemoteProtocolError:
        assert codec.stats.rejected == 1
    else:
        assert codec.stats.accepted == 1


_leaf = (st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats()
         | st.text(max_size=20) | st.binary(max_size=60))
_values = st.recursive(_leaf, lambda c: st.lists(c, max_size=5)
                       | st.dictionaries(st.text(max_size=12), c, max_size=5), max_leaves=10)
_keys = st.sampled_from(["period_s", "client_name", "client_version", "role", "motors",
                         "motor_ids", "flags", "records", "items", "node_id", "re", "cmd",
                         "status", "reason", "state", "allowed", "data", "cycle", "on",
                         "node_ids", "obj", "value", "gains", "motor_id", "control_mode"])


@settings(max_examples=400, deadline=None)
@given(st.sampled_from([int(t) for t in MessageType]),
       st.dictionaries(_keys, _values, max_size=8))
def test_arbitrary_bodies_only_raise_remote_protocol_error(msg_type: int,
                                                           body: dict[str, Any]) -> None:
    with contextlib.suppress(RemoteProtocolError):
        Codec().decode(_env(body, msg_type))


@settings(max_examples=1000, deadline=None)
@given(st.sampled_from(range(len(SAMPLES))), st.data())
def test_mutated_valid_datagrams_only_raise_remote_protocol_error(i: int,
                                                                  data: st.DataObject) -> None:
    raw = bytearray(enc(SAMPLES[i]))
    for _ in range(data.draw(st.integers(1, 4))):
        pos = data.draw(st.integers(0, len(raw) - 1))
        raw[pos] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(1, len(raw)))
    try:
        msg = Codec().decode(bytes(raw[:cut]))
    except RemoteProtocolError:
        return
    # whatever got through is a well-formed message that re-encodes
    Codec().encode(msg.body, seq=msg.seq, session_id=msg.session_id,
                   timestamp_s=msg.timestamp_s, validate=True)


def test_limits_are_configurable() -> None:
    codec = Codec(limits=Limits(max_str_len=8))
    with pytest.raises(RemoteProtocolError) as info:
        codec.decode(enc(m.Connect(0.004, "a long client name")))
    assert info.value.category == RejectCategory.TOO_LARGE


def _nesting(v: Any) -> int:
    if isinstance(v, dict):
        return 1 + max((_nesting(x) for x in v.values()), default=0)
    if isinstance(v, (list, tuple)):
        return 1 + max((_nesting(x) for x in v), default=0)
    return 0


@pytest.mark.parametrize("body", SAMPLES, ids=lambda b: type(b).__name__)
def test_a_valid_body_nests_no_deeper_than_its_schema(body: Any) -> None:
    # the decoder walks the depth of a body only after the schema refused it, which is
    # exact only while no valid body nests deeper than its type's schema depth
    from marmctl.protocol.codec import _BODY_DEPTH

    wire = msgpack.unpackb(enc(body), use_list=False)[5]
    assert 1 <= _nesting(wire) <= _BODY_DEPTH[body.MSG_TYPE]


def test_a_depth_limit_below_the_schema_is_still_enforced() -> None:
    # START_MOTORS: body -> motors -> motor -> gains (4 levels, the envelope is a 5th)
    data = enc(next(b for b in SAMPLES if isinstance(b, m.StartMotors)))
    assert Codec(limits=Limits(max_depth=5)).decode(data).msg_type == MessageType.START_MOTORS
    with pytest.raises(RemoteProtocolError) as info:
        Codec(limits=Limits(max_depth=4)).decode(data)
    assert info.value.category == RejectCategory.TOO_DEEP
    assert info.value.msg_type == MessageType.START_MOTORS and info.value.seq == 5

"""The procedure file format: shipped examples are valid; every mistake is refused with
the file, the line and the key; the step sequence is checked against figure 5."""

from __future__ import annotations

from pathlib import Path

import pytest

from marmctl.errors import ConfigError
from marmctl.procedures.schema import (
    BrakesCheck,
    ExpectStep,
    FtCheck,
    GravityCompStep,
    InjectStep,
    MoveToStep,
    NoFaultsCheck,
    ReleaseBrakesStep,
    SafetyEventCheck,
    SdoExpectation,
    SdoReadStep,
    StartMotorsStep,
    TorqueTrajectoryStep,
    WaitStep,
    load_procedure,
)
from marmctl.protocol.messages import BrakeStatus, ControlMode, FaultKind, SafetyCause

ROOT = Path(__file__).resolve().parents[2]
PROCEDURES = ROOT / "configs" / "procedures"
DRIVES = tuple(10 * a + j for a in (1, 2, 3) for j in range(1, 7))

HEAD = "name: t\nsteps:\n  - connect\n  - discover\n"


def write(tmp_path: Path, text: str, name: str = "p.yaml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


@pytest.mark.parametrize("name", ["smoke", "calibration_check", "gmv", "fault_reactions"])
def test_shipped_procedures_are_valid(name: str) -> None:
    proc = load_procedure(PROCEDURES / f"{name}.yaml")
    assert proc.steps and proc.steps[0].kind == "connect"
    assert all(s.line > 0 for s in proc.steps)
    assert proc.period_ms == 4


def test_steps_are_parsed_into_typed_parameters(tmp_path: Path) -> None:
    path = write(tmp_path, HEAD + """\
  - start_motors: {joints: all, mode: impedance, gains: [500, 5, 1.0, 0.7, 0.007]}
  - release_brakes: {confirm: telemetry, timeout_s: 0.3}
  - name: arm 1 wrist
    move_to: {positions: {16: 0.1}, relative: true, duration_s: 0.5, tolerance_rad: null}
  - torque_trajectory: {duration_s: 1, offsets: {16: {amplitude_Nm: 0.2, frequency_hz: 1}}}
  - gravity_comp: {duration_s: 2, ramp_s: 0.5}
  - wait: 0.25
  - expect: {no_faults: true, brakes: released, ft: {nodes: [17], force_N: [-10, 10]},
             within_s: 1}
  - sdo_read: {node: 11, object: 0x1017, expect: {min: 50, max: 200}}
""")
    proc = load_procedure(path)
    start = proc.steps[2]
    assert isinstance(start, StartMotorsStep)
    assert start.joints == DRIVES and start.mode is ControlMode.IMPEDANCE
    assert start.gains == (500.0, 5.0, 1.0, 0.7, 0.007)
    release = proc.steps[3]
    assert isinstance(release, ReleaseBrakesStep)
    assert release.confirm == "telemetry" and release.timeout_s == 0.3
    move = proc.steps[4]
    assert isinstance(move, MoveToStep) and move.name == "arm 1 wrist"
    assert move.relative and move.tolerance_rad is None and dict(move.positions) == {16: 0.1}
    torque = proc.steps[5]
    assert isinstance(torque, TorqueTrajectoryStep) and dict(torque.offsets) == {16: (0.2, 1.0)}
    grav = proc.steps[6]
    assert isinstance(grav, GravityCompStep) and grav.drift_limit_rad == 0.02
    assert isinstance(proc.steps[7], WaitStep) and proc.steps[7].seconds == 0.25
    expect = proc.steps[8]
    assert isinstance(expect, ExpectStep) and expect.within_s == 1
    kinds = {type(c) for c in expect.checks}
    assert kinds == {NoFaultsCheck, BrakesCheck, FtCheck}
    brakes = next(c for c in expect.checks if isinstance(c, BrakesCheck))
    assert brakes.status is BrakeStatus.RELEASED and brakes.joints == DRIVES
    sdo = proc.steps[9]
    assert isinstance(sdo, SdoReadStep) and sdo.object == "0x1017"
    assert sdo.expect == SdoExpectation(min=50, max=200)
    assert [s.line for s in proc.steps] == [3, 4, 5, 6, 7, 9, 10, 11, 12, 14]


@pytest.mark.parametrize(("body", "line", "fragment"), [
    ("  - jump: {}\n", 5, "unknown step 'jump'"),
    ("  - start_motors: {joints: [17]}\n", 5, "node 17 is the ft6 arm1_wrist_ft, not a drive"),
    ("  - start_motors: {joints: [99]}\n", 5, "node 99 is not in the robot topology"),
    ("  - start_motors: {joints: [11], mode: fast}\n", 5, "'fast' is not one of"),
    ("  - start_motors: {joints: [11], gains: [1, 2]}\n", 5, "expected 5 gains"),
    ("  - start_motors: {joints: [11], speed: 1}\n", 5, "steps[2].start_motors.speed: "
                                                      "unknown key"),
    ("  - start_motors: {joints: [11]}\n  - release_brakes: {timeout_s: -1}\n", 6,
     "must be a finite number > 0"),
    ("  - wait: {seconds: 1, extra: 2}\n", 5, "unknown key"),
    ("  - sdo_read: {node: 11}\n", 5, "missing key 'object'"),
    ("  - record: {path: out.txt}\n", 5, "the suffix must be .mcap or .csv"),
    ("  - expect: {}\n", 5, "at least one check"),
    ("  - expect: {ft: {nodes: [11], force_N: [1, 2]}}\n", 5, "not a ft6"),
    ("  - expect: {ft: {force_N: [3, 2]}}\n", 5, "low 3 > high 2"),
    ("  - {start_motors: {joints: [11]}, stop_motors: null}\n", 5, "exactly one of"),
])
def test_mistakes_are_refused_with_file_line_and_key(tmp_path: Path, body: str, line: int,
                                                     fragment: str) -> None:
    path = write(tmp_path, HEAD + body)
    with pytest.raises(ConfigError) as info:
        load_procedure(path)
    text = str(info.value)
    assert text.startswith(f"{path}:{line}: "), text
    assert fragment in text


@pytest.mark.parametrize(("text", "line", "fragment"), [
    ("steps:\n  - discover\n", 2, "put a 'connect' step first"),
    ("steps:\n  - connect\n  - start_motors: {joints: [11]}\n", 3,
     "put a 'discover' step before"),
    (HEAD + "  - release_brakes\n", 5, "no motor is started"),
    (HEAD + "  - start_motors: {joints: [11]}\n  - move_to: {positions: {12: 0.1}}\n", 6,
     "joint(s) [12] are not started"),
    (HEAD + "  - start_motors: {joints: [11], mode: position}\n"
     "  - gravity_comp: {duration_s: 1}\n", 6, "not in impedance mode"),
    (HEAD + "  - start_motors: {joints: [11], mode: velocity}\n"
     "  - move_to: {positions: {11: 0.1}}\n", 6, "not in position or impedance mode"),
    (HEAD + "  - start_motors: {joints: [11]}\n  - sdo_write: {node: 11, values: "
     "{user_data.uint8_value: 1}}\n", 6, "SDO writes are refused while motors are started"),
    (HEAD + "  - start_motors: {joints: [11]}\n  - start_motors: {joints: [12]}\n", 6,
     "already started"),
    ("steps:\n  - connect\n  - connect\n", 3, "already connected"),
])
def test_the_sequence_follows_the_client_state_machine(tmp_path: Path, text: str,
                                                       line: int, fragment: str) -> None:
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_procedure(path)
    assert str(info.value).startswith(f"{path}:{line}: "), str(info.value)
    assert fragment in str(info.value)


def test_bad_yaml_and_empty_files(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"p\.yaml:\d+: invalid YAML"):
        load_procedure(write(tmp_path, "steps:\n  - [unclosed\n"))
    with pytest.raises(ConfigError, match="no steps"):
        load_procedure(write(tmp_path, "steps: []\n"))
    with pytest.raises(ConfigError, match="missing key 'steps'"):
        load_procedure(write(tmp_path, "name: x\n"))
    with pytest.raises(ConfigError, match=r"outside 2\.00\.\.4\.44 ms"):
        load_procedure(write(tmp_path, "period_ms: 5\nsteps: [connect]\n"))


def test_sdo_expectations() -> None:
    assert SdoExpectation(equals=1.0, tolerance=0.1).check(1.05) is None
    assert "!=" in (SdoExpectation(equals=1.0, tolerance=0.01).check(1.05) or "")
    assert SdoExpectation(equals="marm-fw 1.0.0").check("marm-fw 1.0.0") is None
    assert SdoExpectation(min=1).check(0) == "0 < min 1"
    assert SdoExpectation(max=1).check(2) == "2 > max 1"
    assert SdoExpectation(one_of=(1, 2)).check(3) == "3 not one of [1, 2]"
    assert SdoExpectation(min=0).check("text") is not None  # not a number
    assert SdoExpectation(equals=5, tolerance=0.5).describe() == "== 5 ± 0.5"


#: issue 14.1: `procedure check` said OK and `procedure run` drove 16 into its end stop
PAST_THE_LIMIT = """\
steps:
  - connect
  - discover
  - start_motors: {joints: [16], mode: position}
  - release_brakes
  - move_to: {positions: {16: 9.0}, duration_s: 1.0}
  - engage_brakes
  - stop_motors
"""


def test_a_literal_target_past_the_urdf_limit_is_reported_with_its_line(
        tmp_path: Path) -> None:
    path = write(tmp_path, PAST_THE_LIMIT)
    with pytest.raises(ConfigError) as info:
        load_procedure(path)
    assert str(info.value) == (
        f"{path}:6: steps[4].move_to.positions[16]: target +9.0000 rad of joint 16 is "
        "outside its limits -3.0000..+3.0000 rad (arm1_joint6 in marm.urdf)")


def test_check_reports_every_error_not_the_first(tmp_path: Path) -> None:
    """Issue 14.11: one line per error, in file order, each with its line; the gains
    (EDS 0x2002 low limit 0), a target, a relative move too fast, the peak speed of a
    move from the previous literal target, a sequence error and a malformed step."""
    path = write(tmp_path, HEAD + """\
  - start_motors: {joints: [16, 26], mode: impedance, gains: [1000, -10, 1, 0.7, -1]}
  - release_brakes
  - move_to: {positions: {16: 9.0}, duration_s: 1.0}
  - move_to: {positions: {26: 0.5, 16: 0.4}, relative: true, duration_s: 0.1}
  - move_to: {positions: {16: 2.0}, duration_s: 1.0}
  - move_to: {positions: {16: -2.0}, duration_s: 0.5}
  - sdo_write: {node: 11, values: {user_data.uint8_value: 1}}
  - hold: {duration_s: 1, speed: 2}
  - engage_brakes
  - stop_motors
""")
    with pytest.raises(ConfigError) as info:
        load_procedure(path)
    lines = str(info.value).splitlines()
    assert [int(text.split(":")[1]) for text in lines] == [5, 5, 7, 8, 8, 10, 11, 12]
    assert "joints [16, 26]: impedance gain damping = -10 is below 0" in lines[0]
    assert "joints [16, 26]: impedance gain tau_d = -1 is below 0" in lines[1]
    assert "target +9.0000 rad of joint 16 is outside" in lines[2]
    assert "joint 26 would peak at 9.375 rad/s" in lines[3]
    assert "joint 16 would peak at 7.500 rad/s" in lines[4]
    assert "the move needs 0.25 s or more" in lines[4]
    assert lines[5].endswith("from +2.0000 rad (the move of line 9): joint 16 would peak "
                             "at 15.000 rad/s, above its velocity limit 3.000 rad/s "
                             "(arm1_joint6 in marm.urdf); the move needs 2.5 s or more")
    assert "SDO writes are refused while motors are started" in lines[6]
    assert "steps[9].hold.speed: unknown key" in lines[7]


def test_gains_are_checked_against_the_eds_and_the_mode(tmp_path: Path) -> None:
    ok = HEAD + "  - start_motors: {joints: [11], mode: torque, gains: [0, 0, 0, 0, 0]}\n"
    load_procedure(write(tmp_path, ok))
    bad = HEAD + "  - start_motors: {joints: [11], mode: position, gains: [-1, 0, 10, 0, 0]}\n"
    with pytest.raises(ConfigError, match=r":5: steps\[2\]\.start_motors\.gains: joint 11: "
                                          r"position gain Kp = -1 is below 0, the low limit "
                                          r"of EDS 0x2002:1 gains\.gain_1"):
        load_procedure(write(tmp_path, bad))


def test_reset_faults_step(tmp_path: Path) -> None:
    proc = load_procedure(write(tmp_path, HEAD + "  - reset_faults: {joints: [16]}\n"
                                "  - reset_faults\n"))
    assert [s.kind for s in proc.steps][-2:] == ["reset_faults", "reset_faults"]
    with pytest.raises(ConfigError, match=r":6: .*refused while motors run"):
        load_procedure(write(tmp_path, HEAD + "  - start_motors: {joints: [16]}\n"
                                       "  - reset_faults\n"))


def test_fault_steps_and_safety_event_checks_are_parsed() -> None:
    proc = load_procedure(PROCEDURES / "fault_reactions.yaml")
    injects = [s for s in proc.steps if isinstance(s, InjectStep)]
    assert [(s.fault, s.node, s.clear) for s in injects][:3] == [
        (FaultKind.NODE_LOST, 23, False), (FaultKind.NODE_LOST, 23, True),
        (FaultKind.EMCY, 12, False)]
    assert injects[-1].fault is FaultKind.ALL and injects[-1].clear
    checks = [c for s in proc.steps if isinstance(s, ExpectStep) for c in s.checks
              if isinstance(c, SafetyEventCheck)]
    assert checks[0] == SafetyEventCheck(SafetyCause.NODE_LOST, 23)
    refused = [s for s in proc.steps if isinstance(s, ReleaseBrakesStep) and s.expect_refusal]
    assert len(refused) == 1


@pytest.mark.parametrize(("body", "fragment"), [
    ("  - inject: {node: 12, fault: gremlins}\n", "'gremlins' is not one of"),
    ("  - inject: {node: 40, fault: brake_stuck}\n", "node 40 is the imu"),
    ("  - inject: {fault: node_lost}\n", "missing key 'node'"),
    ("  - inject: {fault: all}\n", "'all' only clears faults"),
    ("  - inject: {node: 12, fault: emcy, delta_degC: 5}\n", "only for fault over_temperature"),
    ("  - inject: {node: 12, fault: node_lost, code: 5}\n", "only for faults emcy and"),
    ("  - inject: {node: 12, fault: sdo_timeout}\n", "sdo_timeout needs 'code'"),
    ("  - expect: {safety_event: {cause: meteor}}\n", "'meteor' is not one of"),
    ("  - expect: {safety_event: {cause: emcy, node: 99}}\n", "node 99 is not in the robot"),
    ("  - start_motors: {joints: [11]}\n  - release_brakes: {confirm: telemetry, "
     "expect_refusal: true}\n", "only with confirm: ack"),
])
def test_fault_step_mistakes_are_refused(tmp_path: Path, body: str, fragment: str) -> None:
    with pytest.raises(ConfigError) as info:
        load_procedure(write(tmp_path, HEAD + body))
    assert fragment in str(info.value)
    assert ":5: " in str(info.value) or ":6: " in str(info.value)


def test_an_expected_safety_stop_ends_the_started_motors(tmp_path: Path) -> None:
    text = HEAD + ("  - start_motors: {joints: [11]}\n  - inject: {node: 12, fault: emcy}\n"
                   "  - expect: {state: motors_stopped, within_s: 0.1}\n"
                   "  - start_motors: {joints: [11]}\n")
    assert load_procedure(write(tmp_path, text)).steps[-1].kind == "start_motors"


@pytest.mark.parametrize(("body", "message"), [
    ("  - wait: soon\n", "steps[2].wait: expected a number, got 'soon'"),
    ("  - expect: {brakes: sometimes}\n",
     "steps[2].expect.brakes: 'sometimes' is not one of: released, engaged"),
    ("  - expect: {temperature: hot}\n",
     "steps[2].expect.temperature: expected a number, got 'hot'"),
])
def test_a_shorthand_is_named_as_written(tmp_path: Path, body: str, message: str) -> None:
    """``wait: 0.25`` is ``wait: {seconds: 0.25}``; its error names the key in the file."""
    path = write(tmp_path, HEAD + body)
    with pytest.raises(ConfigError) as info:
        load_procedure(path)
    assert str(info.value) == f"{path}:5: {message}"


def test_every_error_of_one_step_is_reported(tmp_path: Path) -> None:
    path = write(tmp_path, HEAD + "  - start_motors: {joints: [11]}\n"
                 "  - torque_trajectory: {duration_s: 1, offsets: {11: {amplitude_Nm: x}}}\n")
    with pytest.raises(ConfigError) as info:
        load_procedure(path)
    assert str(info.value).splitlines() == [
        f"{path}:6: steps[3].torque_trajectory.offsets[11].amplitude_Nm: expected a number, "
        "got 'x'",
        f"{path}:6: steps[3].torque_trajectory.offsets[11].frequency_hz: missing key "
        "'frequency_hz'"]


def test_a_step_without_parameters_refuses_any(tmp_path: Path) -> None:
    path = write(tmp_path, HEAD + "  - stop_motors: {now: true}\n")
    with pytest.raises(ConfigError) as info:
        load_procedure(path)
    assert str(info.value) == (f"{path}:5: steps[2].stop_motors.now: unknown key "
                               "(expected no parameters)")

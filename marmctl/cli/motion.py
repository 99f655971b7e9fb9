"""Motor, brake and LED commands, and ``marmctl move``.

``motors start IDS --mode ...``, ``motors stop [IDS]``, ``motors status [IDS]``,
``motors reset [IDS]`` (CiA 402 fault reset),
``brakes release|engage IDS``, ``leds on|off IDS`` and ``move IDS --to RAD --time S``.

Safety shapes these commands: the server stops the motors (brakes engaged, actuators
idle) when the controlling client disconnects. A one-shot ``marmctl`` command is one
session, so a command that starts motors runs its whole sequence inside it and stops
them before it exits; ``marmctl shell`` keeps one session across commands, which is
where ``motors start`` followed by ``brakes release`` makes sense. ``move`` is the whole
sequence in one command: start (if needed), release the brakes, stream a minimum-jerk
(quintic) profile every 3 ms (``--period-ms``), LAST_REF, engage the brakes, stop (if it
started them). Ctrl-C or an error on the way stops the references, engages the brakes and, for
motors the command started, stops them.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import click

from marmctl.cli.connection import WrongState, in_shell, open_client, safe_stop
from marmctl.cli.context import CliContext
from marmctl.cli.ids import DRIVE_IDS
from marmctl.cli.output import emit, make_progress, print_table
from marmctl.cli.robot_config import robot_config
from marmctl.cli.telemetry import wait_for_motors
from marmctl.control.ids import format_ids
from marmctl.control.telemetry import stale_after_s, telemetry_age_s
from marmctl.errors import MarmError

if TYPE_CHECKING:
    from marmctl.client import MarmClient
    from marmctl.protocol.messages import ControlMode

_MODES = ("position", "velocity", "impedance", "torque", "idle")
_ONE_SHOT_NOTE = ("one-shot session: disconnecting stops the motors (safety), so they "
                  "run only while this command does; use `marmctl shell` to keep them")


def _mode(name: str) -> ControlMode:
    from marmctl.protocol.messages import ControlMode

    return ControlMode[name.upper()]


def _parse_gains(text: str | None, mode: ControlMode) -> tuple[float, ...]:
    """``g1,g2,g3,g4,g5`` -> 5 finite floats; None -> the mode's defaults."""
    from marmctl.client import DEFAULT_GAINS

    if text is None:
        return tuple(DEFAULT_GAINS.get(mode, (0.0, 0.0, 0.0, 0.0, 0.0)))
    try:
        gains = tuple(float(g) for g in text.split(","))
    except ValueError:
        raise click.BadParameter(f"{text!r}: gains are 5 numbers g1,g2,g3,g4,g5",
                                 param_hint="--gains") from None
    if len(gains) != 5 or not all(math.isfinite(g) for g in gains):
        raise click.BadParameter(f"{text!r}: gains are 5 finite numbers g1,g2,g3,g4,g5 "
                                 f"(got {len(gains)})", param_hint="--gains")
    return gains


def _per_joint(text: str, ids: Sequence[int], hint: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise click.BadParameter(f"{text!r}: give RAD or one RAD per joint, comma-separated",
                                 param_hint=hint) from None
    if not all(math.isfinite(v) for v in values):
        raise click.BadParameter(f"{text!r}: values must be finite", param_hint=hint)
    if len(values) == 1:
        return values * len(ids)
    if len(values) != len(ids):
        raise click.BadParameter(f"{len(values)} values for {len(ids)} joints "
                                 f"({format_ids(ids)}): give one value, or one per joint",
                                 param_hint=hint)
    return values


def _names(obj: CliContext) -> dict[int, str]:
    return {n.node_id: n.name for n in robot_config(obj).nodes}


# --- motors --------------------------------------------------------------------------


@click.group()
def motors() -> None:
    """Start, stop and inspect the joint controllers."""


@motors.command("start")
@click.argument("ids", type=DRIVE_IDS)
@click.option("--mode", type=click.Choice(_MODES, case_sensitive=False), required=True,
              help="Control mode of the joint controllers (idle: enabled, no torque, "
                   "brakes kept engaged).")
@click.option("--gains", metavar="G1,G2,G3,G4,G5",
              help="The 5 gains (position: Kp,Ki,Kd,0,0 — default 200,0,10,0,0; "
                   "impedance: stiffness,damping,tau_p,tau_f,tau_d — default "
                   "1000,10,1.0,0.7,0.007; other modes: zeros), checked against the EDS "
                   "limits of 0x2002 (none negative).")
@click.option("--hold", "hold_s", type=click.FloatRange(0.0, 86400.0), default=0.0,
              show_default=True,
              help="One-shot only: keep the motors running this many seconds (Ctrl-C ends "
                   "early), then engage the brakes and stop them.")
@click.pass_obj
def motors_start(obj: CliContext, ids: tuple[int, ...], mode: str, gains: str | None,
                 hold_s: float) -> None:
    """START_MOTORS: start the controllers of IDS (11,12 / 11-16 / arm1 / all).

    Brakes stay engaged (release them with `brakes release IDS`; not in idle mode,
    whose joints have no torque and would fall). As a one-shot command
    (outside `marmctl shell`) the whole sequence runs in one session because
    disconnecting stops the motors (safety): start, report, keep them for --hold
    seconds, then engage the brakes and stop them. In the shell they keep running until
    `motors stop`.
    """
    control_mode = _mode(mode)
    g = _parse_gains(gains, control_mode)
    names = _names(obj)
    with open_client(obj, describe=True) as client:
        client.start_motors({i: (control_mode, g) for i in ids})
        shell = in_shell()
        started_docs: list[dict[str, Any]] = [{"motor_id": i, "name": names.get(i, ""),
                                                "mode": control_mode.name,
                                                "gains": list(g)} for i in ids]
        doc = {"started": started_docs, "session": "shell" if shell else "one-shot",
               "hold_s": 0.0 if shell else hold_s}

        def render() -> None:
            from rich.table import Table

            table = Table(title=f"motors started: {format_ids(ids)}")
            for col in ("id", "name", "mode", "gains"):
                table.add_column(col)
            for d in started_docs:
                table.add_row(str(d["motor_id"]), d["name"], d["mode"],
                              ", ".join(f"{x:g}" for x in d["gains"]))
            print_table(obj, table)

        emit(obj, doc, render)
        if not shell:
            obj.progress(_ONE_SHOT_NOTE)
            _hold(client, hold_s)


def _hold(client: MarmClient, hold_s: float) -> None:
    """Keep the session (the keep-alive pings run) for ``hold_s`` or until a safety stop.

    :raises SafetyStop: the server stopped the robot meanwhile.
    """
    from marmctl.errors import SafetyStop
    from marmctl.protocol.messages import SafetyAction

    end = time.monotonic() + hold_s
    while time.monotonic() < end:
        event = client.last_safety_event
        if event is not None and event.action == SafetyAction.RECOVERY:
            raise SafetyStop(event.detail or event.cause.name, event.cause)
        time.sleep(min(0.05, max(0.0, end - time.monotonic())))


@motors.command("stop")
@click.argument("ids", type=DRIVE_IDS, required=False)
@click.pass_obj
def motors_stop(obj: CliContext, ids: tuple[int, ...] | None) -> None:
    """Engage the brakes, then STOP_MOTORS (IDS, default: every started motor).

    A one-shot session starts with no motors running (the server stopped those of the
    previous session when it disconnected): then there is nothing to stop.
    """
    from marmctl.protocol.states import ClientState

    with open_client(obj, describe=False) as client:
        started = sorted(client.started_motors)
        wanted = sorted(ids) if ids else started
        on = client.state in (ClientState.MOTORS_STARTED, ClientState.MOTORS_CONTROLLED)
        if not on or not wanted:
            emit(obj, {"stopped": []}, lambda: obj.out.print(
                "no motors are started in this session: nothing to stop", highlight=False))
            return
        not_started = [i for i in wanted if i not in started]
        if not_started:
            raise WrongState(f"motors stop: motor(s) {format_ids(not_started)} not started "
                             f"(started: {format_ids(started)})", 0x09, client.state,
                             ())
        if client.state == ClientState.MOTORS_CONTROLLED:
            safe_stop(client, obj, stop_motors=False, why="motors stop")
        client.engage_brakes(wanted)
        client.stop_motors(wanted if ids else None)
    emit(obj, {"stopped": wanted}, lambda: obj.out.print(
        f"motors stopped: {format_ids(wanted)} (brakes engaged)", highlight=False))


@motors.command("reset")
@click.argument("ids", type=DRIVE_IDS, required=False)
@click.pass_obj
def motors_reset(obj: CliContext, ids: tuple[int, ...] | None) -> None:
    """CiA 402 fault reset of IDS (default: every drive): clears a latched drive fault
    (LINK_ENCODER, PARAMS_OUT_OF_RANGE, ...) once its cause is gone.

    Done once the fault bits and the FAULT state are gone; a fault whose cause is still
    there is reported (exit 4). Refused while motors run: `motors stop` first.
    """
    from marmctl.protocol.messages import FaultBits

    wanted = list(ids) if ids else list(robot_config(obj).drive_ids)
    with open_client(obj, describe=True) as client:
        client.reset_faults(ids or None)
        found = wait_for_motors(client, wanted)
    docs = [{"motor_id": i, "cia402_state": found[i].cia402_state.name,
             "faults": [f.name for f in FaultBits if int(found[i].fault_bits) & int(f)]}
            for i in wanted]
    emit(obj, {"reset": wanted, "motors": docs}, lambda: obj.out.print(
        f"fault reset: {format_ids(wanted)} (no fault left)", highlight=False))


@motors.command("status")
@click.argument("ids", type=DRIVE_IDS, required=False)
@click.pass_obj
def motors_status(obj: CliContext, ids: tuple[int, ...] | None) -> None:
    """The latest motor telemetry of IDS (default: every drive): CiA 402 state, mode,
    brake, position, velocity, torque, temperature, faults."""
    from marmctl.protocol.messages import FaultBits

    wanted = list(ids) if ids else list(robot_config(obj).drive_ids)
    names = _names(obj)
    with open_client(obj, describe=True, role="observer") as client:
        found = wait_for_motors(client, wanted)
        started = client.started_motors
        age = telemetry_age_s(client) or 0.0
        stale = age > stale_after_s(client)
    docs: list[dict[str, Any]] = []
    for i in wanted:
        s = found[i]
        faults = [f.name for f in FaultBits if int(s.fault_bits) & int(f)]
        docs.append({
            "motor_id": i, "name": names.get(i, ""), "started": i in started,
            "cia402_state": s.cia402_state.name, "control_mode": s.control_mode.name,
            "brake": s.brake_status.name, "position_rad": round(s.link_position_rad, 6),
            "velocity_rad_s": round(s.link_velocity_rad_s, 6),
            "torque_Nm": round(s.torque_Nm, 4),
            "motor_temperature_degC": round(s.motor_temperature_degC, 2),
            "faults": faults, "error_register": s.error_register,
            "age_s": round(age, 4), "stale": stale})
    if stale:  # the server went quiet (or this session was busy): say so, with the age
        obj.err.print(f"marmctl: warning: this motor data is {age:.2f} s old (stale: the "
                      "server sends it every period; is it still running?)",
                      highlight=False)

    def render() -> None:
        from rich.table import Table

        table = Table(title="motors" + (f" (stale: data {age:.2f} s old)" if stale
                                        else ""))
        for col in ("id", "name", "CiA 402", "mode", "brake", "pos rad", "vel rad/s",
                    "torque Nm", "temp °C", "faults"):
            table.add_column(col)
        for d in docs:
            table.add_row(str(d["motor_id"]), d["name"], d["cia402_state"],
                          d["control_mode"], d["brake"], f"{d['position_rad']:+.4f}",
                          f"{d['velocity_rad_s']:+.4f}", f"{d['torque_Nm']:+.2f}",
                          f"{d['motor_temperature_degC']:.1f}",
                          ", ".join(d["faults"]) or "none",
                          style="red" if d["faults"] else None)
        print_table(obj, table)

    emit(obj, docs, render)


# --- brakes and LEDs -----------------------------------------------------------------


@click.group()
def brakes() -> None:
    """Release or engage brakes (needs the motors started in the same session)."""


def _brakes(obj: CliContext, ids: tuple[int, ...], release: bool) -> None:
    what = "released" if release else "engaged"
    with open_client(obj, describe=False) as client:
        if release:
            client.release_brakes(ids)
        else:
            client.engage_brakes(ids)
    emit(obj, {"brakes": what, "ids": list(ids)}, lambda: obj.out.print(
        f"brakes {what}: {format_ids(ids)}", highlight=False))


@brakes.command("release")
@click.argument("ids", type=DRIVE_IDS)
@click.pass_obj
def brakes_release(obj: CliContext, ids: tuple[int, ...]) -> None:
    """RELEASE_BRAKES of IDS; done once every brake reads RELEASED.

    The motors must be started in the same session (`marmctl shell`); a one-shot
    command has none started, and disconnecting engages the brakes again anyway.
    """
    _brakes(obj, ids, release=True)


@brakes.command("engage")
@click.argument("ids", type=DRIVE_IDS)
@click.pass_obj
def brakes_engage(obj: CliContext, ids: tuple[int, ...]) -> None:
    """ENGAGE_BRAKES of IDS; done once every brake reads ENGAGED."""
    _brakes(obj, ids, release=False)


@click.group()
def leds() -> None:
    """Switch the drives' LEDs on or off."""


def _leds(obj: CliContext, ids: tuple[int, ...], on: bool) -> None:
    with open_client(obj, describe=False) as client:
        client.set_leds(ids, on)
    state = "on" if on else "off"
    emit(obj, {"leds": state, "ids": list(ids)}, lambda: obj.out.print(
        f"leds {state}: {format_ids(ids)}", highlight=False))


@leds.command("on")
@click.argument("ids", type=DRIVE_IDS)
@click.pass_obj
def leds_on(obj: CliContext, ids: tuple[int, ...]) -> None:
    """SET_LEDS on for IDS."""
    _leds(obj, ids, True)


@leds.command("off")
@click.argument("ids", type=DRIVE_IDS)
@click.pass_obj
def leds_off(obj: CliContext, ids: tuple[int, ...]) -> None:
    """SET_LEDS off for IDS."""
    _leds(obj, ids, False)


# --- move ------------------------------------------------------------------------------


def _check_move(client: MarmClient, ids: Sequence[int], start: Sequence[float],
                target: Sequence[float], duration_s: float, hint: str) -> None:
    """The shared check of a move (:mod:`marmctl.motion_limits`) as a usage error."""
    from marmctl.control.stream import check_move
    from marmctl.errors import MotionRefused

    try:
        check_move(client, dict(zip(ids, start, strict=True)),
                   dict(zip(ids, target, strict=True)), duration_s)
    except MotionRefused as exc:
        speed = any("would peak at" in p for p in exc.problems)
        raise click.BadParameter(
            "; ".join(p.replace("the move needs", "use --time").replace(" s or more",
                                                                        " or more")
                      for p in exc.problems)
            + "; nothing was moved",
            param_hint="--time" if speed and not any("outside" in p for p in exc.problems)
            else hint) from None


class _Positions:
    """The measured link positions of some motors from the latest MOTOR_STATUS, cheaply
    (one index per telemetry message, no per-motor record objects)."""

    def __init__(self, client: MarmClient, ids: Sequence[int]) -> None:
        import numpy as np

        self.client = client
        self.ids = list(ids)
        self._records: Any = None
        self._rows: Any = None
        self._nan = np.full(len(self.ids), math.nan)

    def now(self) -> Any:
        """An array of positions (NaN for a motor without telemetry)."""
        import numpy as np

        t = self.client.motor_status()
        if t is None:
            return self._nan
        rec = t.records
        if rec is not self._records:
            index = {int(m): k for k, m in enumerate(rec["motor_id"])}
            self._rows = [index.get(i, -1) for i in self.ids]
            self._records = rec
        pos = rec["link_position_rad"]
        return np.array([float(pos[k]) if k >= 0 else math.nan for k in self._rows])



@click.command()
@click.argument("ids", type=DRIVE_IDS)
@click.option("--to", "to", metavar="RAD[,RAD...]",
              help="Target position(s), one for all joints or one per joint.")
@click.option("--by", "by", metavar="RAD[,RAD...]",
              help="Relative move from where the joints are (instead of --to).")
@click.option("--time", "duration_s", type=click.FloatRange(0.05, 3600.0), required=True,
              metavar="S", help="Duration of the move in seconds.")
@click.option("--tolerance", "tolerance_rad", type=click.FloatRange(1e-5, 1.0),
              default=0.02, show_default=True, help="Settled when every joint is this close "
                                                    "(rad).")
@click.option("--settle-timeout", "settle_s", type=click.FloatRange(0.0, 60.0),
              default=3.0, show_default=True,
              help="How long to hold the target after the move for the joints to settle.")
@click.option("--mode", type=click.Choice(("position", "impedance"), case_sensitive=False),
              default="position", show_default=True,
              help="Control mode when the command starts the motors itself.")
@click.option("--gains", metavar="G1,G2,G3,G4,G5", help="Gains when the command starts the "
                                                        "motors (default: the mode's).")
@click.option("--period-ms", "period_ms", type=click.FloatRange(2.2, 4.2), default=3.0,
              show_default=True,
              help="Reference period. The server allows a rolling mean of 2.0-4.44 ms; "
                   "3 ms leaves a margin on both sides for a busy client machine.")
@click.pass_obj
def move(obj: CliContext, ids: tuple[int, ...], to: str | None, by: str | None,
         duration_s: float, tolerance_rad: float, settle_s: float, mode: str,
         gains: str | None, period_ms: float) -> None:
    """Move IDS smoothly (minimum-jerk) to --to RAD (or --by RAD) in --time S.

    The whole sequence runs in one session (disconnecting stops the motors, so a
    one-shot command cannot leave them running): start the motors if they are not
    (position mode, default gains), release the brakes, stream the references every
    --period-ms, hold the target until the joints settle (--tolerance), LAST_REF,
    engage the brakes, and stop the motors it started. The targets and the peak speed
    of the move are checked against the URDF joint and velocity limits first, and
    --gains against the EDS limits of 0x2002: nothing moves when one is past its limit.
    Ctrl-C stops the references and engages the brakes.
    """
    import numpy as np

    from marmctl.apps.trajectory import quintic
    from marmctl.control.stream import Reference, ReferenceStream
    from marmctl.protocol.messages import ControlMode

    if (to is None) == (by is None):
        raise click.UsageError("give the target: --to RAD or --by RAD (one of them)")
    control_mode = _mode(mode)
    g = _parse_gains(gains, control_mode)
    hint = "--to" if to is not None else "--by"
    values = _per_joint(to if to is not None else str(by), ids, hint)
    names = _names(obj)
    with open_client(obj, describe=True) as client:
        status = wait_for_motors(client, ids)
        start = [float(status[i].link_position_rad) for i in ids]
        target = values if to is not None else [a + d for a, d in zip(start, values,
                                                                      strict=True)]
        _check_move(client, ids, start, target, duration_s, hint)
        started = client.started_motors
        wrong = [i for i in ids if i in started and started[i].control_mode
                 not in (ControlMode.POSITION, ControlMode.IMPEDANCE)]
        if wrong:
            raise WrongState(
                f"move: motor(s) {format_ids(wrong)} run in "
                f"{started[wrong[0]].control_mode.name} mode; a move needs position or "
                "impedance mode (`motors stop`, then start them again)", 0x0D,
                client.state, ())
        to_start = [i for i in ids if i not in started]
        if to_start:
            client.start_motors({i: (control_mode, g) for i in to_start})
        last_ref: dict[int, float] = {}
        try:
            client.release_brakes(ids)
            # start from where the joints are now that they are free
            now_status = wait_for_motors(client, ids)
            q0 = np.array([now_status[i].link_position_rad for i in ids], dtype=float)
            q1 = np.array(target, dtype=float)
            max_err = np.zeros(len(ids))
            # the control layer's stream: absolute deadlines, its catch-up policy (the
            # server's rate check is a rolling mean over its window), LAST_REF at the end
            server = client.server_status()
            window = server.ref_window if server is not None and server.ref_window else 100
            stream = ReferenceStream(client, window=window)
            settled_at: float | None = None
            path = ", ".join(f"{i} {a:+.4f} -> {b:+.4f} rad" for i, a, b in
                             zip(ids, q0, q1, strict=True)) if len(ids) <= 3 else \
                format_ids(ids)
            obj.progress(f"moving {path} in {duration_s:g} s (Ctrl-C stops safely)")
            measured = _Positions(client, ids)
            with make_progress(obj) as progress, stream:
                task = progress.add_task(f"move {format_ids(ids)}", total=duration_s)

                def next_reference(t: float) -> Reference:
                    """The quintic at ``t``; at the end the target as LAST_REF, once the
                    joints settled (or the settle time is over)."""
                    nonlocal last_ref, max_err, settled_at
                    q, _, _ = quintic(q0, q1, duration_s, t)
                    pos = measured.now()
                    max_err = np.fmax(max_err, np.abs(q - pos))
                    if stream.sent % 25 == 0:
                        progress.update(task, completed=min(t, duration_s))
                    done = False
                    if t >= duration_s:
                        if bool(np.all(np.abs(pos - q1) <= tolerance_rad)):
                            settled_at = t
                            done = True
                        done = done or t >= duration_s + settle_s
                    last_ref = dict(zip(ids, (q1 if done else q).tolist(), strict=True))
                    return Reference(last_ref, last=done)

                stream.control(next_reference)
            refs_sent = stream.sent
            client.engage_brakes(ids)
            if to_start:
                client.stop_motors()
        except BaseException as exc:
            why = "move interrupted" if isinstance(exc, KeyboardInterrupt) else "move failed"
            safe_stop(client, obj, stop_motors=bool(to_start), hold=last_ref or None,
                      why=why)
            raise
        final = wait_for_motors(client, ids)
    joints: list[dict[str, Any]] = []
    for k, i in enumerate(ids):
        f = float(final[i].link_position_rad)
        joints.append({"motor_id": i, "name": names.get(i, ""),
                       "start_rad": round(float(q0[k]), 6),
                       "target_rad": round(float(q1[k]), 6), "final_rad": round(f, 6),
                       "error_rad": round(f - float(q1[k]), 6),
                       "max_tracking_error_rad": round(float(max_err[k]), 6),
                       "settled": abs(f - float(q1[k])) <= tolerance_rad})
    doc = {"ids": list(ids), "duration_s": duration_s, "tolerance_rad": tolerance_rad,
           "settled": settled_at is not None,
           "settle_time_s": None if settled_at is None else round(settled_at - duration_s,
                                                                   4),
           "refs_sent": refs_sent, "late_ticks": stream.late, "overruns": stream.overruns,
           "motors_stopped": bool(to_start), "joints": joints}

    def render() -> None:
        from rich.table import Table

        table = Table(title=f"move {format_ids(ids)} in {duration_s:g} s")
        for col in ("id", "name", "start rad", "target rad", "final rad", "error mrad",
                    "max tracking mrad"):
            table.add_column(col, justify="left" if col == "name" else "right")
        for j in joints:
            table.add_row(str(j["motor_id"]), j["name"], f"{j['start_rad']:+.4f}",
                          f"{j['target_rad']:+.4f}", f"{j['final_rad']:+.4f}",
                          f"{j['error_rad'] * 1e3:+.2f}",
                          f"{j['max_tracking_error_rad'] * 1e3:.2f}",
                          style=None if j["settled"] else "red")
        print_table(obj, table)

    emit(obj, doc, render)
    if settled_at is None:
        off = [j["motor_id"] for j in joints if not j["settled"]]
        raise MarmError(f"move: joint(s) {format_ids(off)} did not settle within "
                        f"{tolerance_rad} rad of the target in {settle_s:g} s after the move "
                        "(brakes engaged); try a longer --time, other --gains or a larger "
                        "--tolerance")

"""Suite-wide: keep the garbage collector's full scans to the current module's objects.

Many tests run a realtime server, an emulated MARM and clients inside the pytest process.
A full collection scans every tracked object of the process while holding the
interpreter lock: late in the suite (300 000+ objects) that paused every thread for
200-470 ms, 44 times in one run, and the in-process robot then saw what a stalled
machine shows (a heartbeat missed for 250 ms, a comm break). With the heap of the earlier
modules frozen, the collections during a run took 120 ms at most, outside the GUI tests
(whose modules make several 100 000 objects themselves). ``marmctl server`` freezes its
long-lived heap after start for the same reason.
"""

from __future__ import annotations

import gc
from collections.abc import Iterator

import pytest


@pytest.fixture(autouse=True, scope="module")
def _long_lived_heap_frozen() -> Iterator[None]:
    """Before each module (the previous module's fixtures are gone by then): collect,
    then freeze what survives, the long-lived heap of the modules so far (imports,
    caches, session-scoped fixtures). Frozen objects are still freed by reference
    counting; only a cycle among them is kept until exit."""
    gc.collect()
    gc.freeze()
    yield


#: the oldest generation's threshold while a timing test runs: no full collection then
_NO_FULL_COLLECTION = 1_000_000


@pytest.fixture(autouse=True)
def _no_full_collection_during_timing_tests(request: pytest.FixtureRequest) -> Iterator[None]:
    """No full garbage collection while a test that brings up a robot runs: in this
    process (test clients, bus recorders at ~21 000 frames/s) one took 17-33 ms, long
    enough for a 500 Hz test client to miss the 10 ms comm-break allowance. Garbage
    cycles wait for the next module's collection; what the client library does for a
    user's stream is ``marmctl.control.realtime.streaming_tuning``."""
    node = request.node
    if node.get_closest_marker("e2e") is None and node.get_closest_marker("realtime") is None:
        yield
        return
    threshold = gc.get_threshold()
    gc.set_threshold(threshold[0], threshold[1], _NO_FULL_COLLECTION)
    try:
        yield
    finally:
        gc.set_threshold(*threshold)


@pytest.fixture(autouse=True, scope="session")
def _server_state_in_a_temporary_directory(tmp_path_factory: pytest.TempPathFactory
                                           ) -> Iterator[None]:
    """Every server a test starts (in process or as ``marmctl server``) writes its
    flight-recorder dumps under a temporary state directory, not the user's, and keeps
    1 s of flight recorder."""
    import os

    saved = {name: os.environ.get(name)
             for name in ("XDG_STATE_HOME", "MARM_FLIGHT_RECORDER_S")}
    os.environ["XDG_STATE_HOME"] = str(tmp_path_factory.mktemp("state"))
    # 1 s of flight recorder, not 10: the suite trips the robot on purpose hundreds of
    # times, and each 10 s dump costs 1.3-2.3 s of CPU (tests/server/test_flight_recorder
    # gives its servers their own length)
    os.environ.setdefault("MARM_FLIGHT_RECORDER_S", "1")
    yield
    for name, old in saved.items():
        if old is None:
            os.environ.pop(name, None)
        else:
            os.environ[name] = old


# --- test tiers ---------------------------------------------------------------------------
# ``e2e``: the test brings up the robot end to end (a marmctl server with the simulated
# MARM, in this process or in its own) or starts any child process; ``gui``: it drives the
# textual GUI; ``realtime``: its verdict rests on timing at the robot's rates (500 Hz
# streams, safety reaction times, jitter), so a loaded machine can void it. `make
# test-fast` runs what is none of these, with a guard that fails a test starting a
# process there: the tables below stay honest.

#: fixtures (``module.function`` where they are defined) that bring up the robot or a process
E2E_FIXTURES = frozenset({
    "conftest.realtime_emulator",
    "marmctl.testing.plugin.marm_server",
    "test_calibration_cli.robot",
    "test_calibration_session.robot",
    "test_cli_conventions.sim_server",
    "test_cli_gating.real_port",
    "test_cli_generic.server",
    "test_cli_link.sim_server",
    "test_cli_monitor.sim_server",
    "test_cli_motion.sim_server",
    "test_cli_sdo.sim_server",
    "test_cli_sdo_raw.server",
    "test_cli_shell.sim_server",
    "test_cli_shell_pty.server_port",
    "test_cli_signals.sim_server",
    "test_client_e2e.server",
    "test_client_lost_safety_event.relay",
    "test_emulated_robot_realtime.emulator_process",
    "test_flight_recorder.server",
    "test_partial_hil_e2e.two_simulators",
    "test_recording_cli.server",
    "test_recording_cli.server_elsewhere",
    "test_server_after_trip.server",
    "test_server_chaos_e2e.rig",
    "test_server_e2e.rig",
    "test_server_gains_check.served",
    "test_server_ladder_e2e.rig",
    "test_server_rejoin.sim_and_server",
    "test_server_takeover_e2e.server",
})
#: tests (node-id prefixes) that start a server or a process in their own body
E2E_TESTS = (
    "tests/apps/test_gravity_job.py::test_without_the_gravity_torque_the_arm_falls",
    "tests/calibration/test_calibration_session.py",
    "tests/cli/test_cli_ids.py::test_bash_completion_through_the_console_script",
    "tests/cli/test_cli_subprocess.py",
    "tests/control/test_supervisor.py",
    "tests/procedures/test_procedures_faults.py",
    "tests/recording/test_can_trace.py::test_bad_arguments_and_a_writer_that_cannot_start",
    "tests/recording/test_can_trace.py::test_server_can_trace_option",
    "tests/recording/test_can_trace.py::test_server_refuses_a_can_trace",
    "tests/recording/test_can_trace.py::test_sync_and_pdo_traffic_reads_back_with_python_can",
    "tests/recording/test_can_trace.py::test_the_real_servers_bus_traffic",
    "tests/recording/test_can_trace.py::test_the_trace_is_closed_properly",
    "tests/recording/test_writer.py::test_kill_9_while_recording",
    "tests/server/test_arm_scope_e2e.py",
    "tests/server/test_classical_can_e2e.py",
    "tests/server/test_server_e2e.py",
    "tests/server/test_server_flood_e2e.py",
    "tests/server/test_server_kill_e2e.py",
    "tests/server/test_shared_image.py::test_reader_never_returns_a_torn_record_from_a_writer_in_another_process",
    "tests/slave_emulators/test_marmsim.py::test_can_logger_joins_and_records",
    "tests/slave_emulators/test_marmsim.py::"
    "test_cross_process_10000_frames_each_way_none_lost_order_kept",
    "tests/slave_emulators/test_persistence.py::test_kill_9_during_store",
    "tests/test_config.py::test_reading_a_config_does_not_slow_the_start_up",
    "tests/test_demo.py",
    "tests/test_sim_process.py",
    "tests/testing/test_plugin.py",
)
#: tests whose verdict rests on timing at the robot's rates: files or whole node ids
#: (``make test`` collects only these for its timing run)
REALTIME_TESTS = (
    # robot jobs streaming at 4 ms, near the band's 4.44 ms edge (a held-up sender trips)
    "tests/apps/test_gmv.py",
    "tests/apps/test_gravity_job.py",
    "tests/apps/test_trajectory_job.py",
    "tests/master/test_master_realtime.py",
    "tests/procedures/test_procedures_faults.py",
    "tests/procedures/test_procedures_measurements.py",
    "tests/procedures/test_procedures_recording.py",
    "tests/procedures/test_procedures_run.py",
    # the server's telemetry, one MOTOR_STATUS per 2 ms cycle for 2 s (beside another
    # worker its link process sent 44 % of the cycles' once: 379 of 854)
    "tests/recording/test_recording_cli.py::"
    "test_recording_the_real_server_matches_what_the_client_saw",
    "tests/server/test_arm_scope_e2e.py",
    # a MarmClient streaming at 4 ms with Rate (beside another worker: means of 4.7 ms
    # and 6.8 ms in two clones, the rate check rightly tripped)
    "tests/server/test_classical_can_e2e.py",
    "tests/server/test_partial_hil_e2e.py",
    "tests/server/test_server_chaos_e2e.py",
    # (its in-process servers' command and session tests are not: no stream, no clock)
    "tests/server/test_server_e2e.py::test_figure6_sequence_with_the_robot_in_one_process",
    "tests/server/test_server_e2e.py::"
    "test_marmclient_at_500_hz_with_rate_streams_60_s_without_a_rate_trip",
    "tests/server/test_server_e2e.py::test_verbose_logging_in_the_spirit_of_figure_8",
    "tests/server/test_server_e2e.py::test_references_at_225_and_500_hz_run_without_a_trip",
    "tests/server/test_server_e2e.py::"
    "test_rates_outside_the_band_trip_the_rate_check_once_the_window_is_full",
    "tests/server/test_server_e2e.py::test_comm_break_engages_the_brakes_on_the_bus",
    "tests/server/test_server_e2e.py::test_a_dropped_drive_stops_everything_safely",
    "tests/server/test_server_flood_e2e.py",
    "tests/server/test_server_kill_e2e.py",
    "tests/server/test_server_ladder_e2e.py",
    "tests/slave_emulators/test_emulated_robot_realtime.py",
    # the realtime emulator's physics rate against the wall clock
    "tests/slave_emulators/test_fast_paths.py::"
    "test_realtime_master_at_the_physics_rate_drives_the_steps",
    "tests/slave_emulators/test_fast_paths.py::test_realtime_physics_runs_on_without_a_master",
    "tests/slave_emulators/test_fast_paths.py::"
    "test_realtime_physics_keeps_its_rate_under_a_slow_master",
    "tests/slave_emulators/test_marmsim.py::"
    "test_cross_process_10000_frames_each_way_none_lost_order_kept",
    "tests/test_demo.py",
)


def _fixture_functions(item: pytest.Item) -> Iterator[str]:
    info = getattr(item, "_fixtureinfo", None)
    for defs in (info.name2fixturedefs.values() if info is not None else ()):
        func = defs[-1].func
        yield f"{func.__module__}.{func.__name__}"


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Mark each test with its tiers (see the tables above)."""
    for item in items:
        node = item.nodeid
        if node.startswith("tests/gui/"):
            item.add_marker(pytest.mark.gui)
        if node.startswith(E2E_TESTS) or node.startswith("tests/gui/") or \
                any(f in E2E_FIXTURES for f in _fixture_functions(item)):
            item.add_marker(pytest.mark.e2e)
        if node.startswith(REALTIME_TESTS):
            item.add_marker(pytest.mark.realtime)


_PROCESS_EVENTS = frozenset({"subprocess.Popen", "os.fork", "os.forkpty", "os.posix_spawn",
                             "os.spawn"})
_running_fast_test: list[str] = []
_processes_started: list[str] = []


#: threads whose processes are a server's own, short-lived, not the test's: the flight
#: recorder's writer forks a child per dump of a trip
_SERVER_OWN_FORKERS = frozenset({"marmctl-flight-recorder"})


def _on_audit_event(event: str, args: tuple[object, ...]) -> None:
    import threading

    if event in _PROCESS_EVENTS and _running_fast_test and \
            threading.current_thread().name not in _SERVER_OWN_FORKERS:
        _processes_started.append(event)


def pytest_configure(config: pytest.Config) -> None:
    """With ``MARM_TEST_TIER`` set (``make test``, ``make test-fast``) listen for processes
    being started, and for multiprocessing's, which raise no audit event: a test without
    the ``e2e`` or ``gui`` marker must start none."""
    import os
    import sys

    if not os.environ.get("MARM_TEST_TIER"):
        return
    import multiprocessing.process

    sys.addaudithook(_on_audit_event)
    start = multiprocessing.process.BaseProcess.start

    def start_noted(self: multiprocessing.process.BaseProcess) -> None:
        _on_audit_event("os.fork", ())
        start(self)

    multiprocessing.process.BaseProcess.start = start_noted  # type: ignore[method-assign]


@pytest.hookimpl(wrapper=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None) -> Iterator[None]:
    """Note the processes started by a test of the fast tier, its fixtures' set-up
    included."""
    _processes_started.clear()
    if item.get_closest_marker("e2e") is None and item.get_closest_marker("gui") is None:
        _running_fast_test.append(item.nodeid)
    try:
        return (yield)
    finally:
        _running_fast_test.clear()


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]
                              ) -> Iterator[pytest.TestReport]:
    """In the fast tier, a test that started a process fails and says what to do."""
    report: pytest.TestReport = yield
    if report.when == "teardown" and _processes_started and report.passed:
        report.outcome = "failed"
        report.longrepr = (f"{item.nodeid} started a process ({_processes_started[0]}) but "
                           "is not marked e2e: add it (or its fixture) to E2E_TESTS or "
                           "E2E_FIXTURES in tests/conftest.py")
    return report

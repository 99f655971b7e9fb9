"""The chaos proxy over real UDP on 127.0.0.1: an echo server behind it, bounded loops."""

from __future__ import annotations

import contextlib
import itertools
import json
import socket
import threading
import time
from collections.abc import Iterator

import pytest
from click.testing import CliRunner

from marmctl.chaos import ChaosProfile, ChaosProxy
from marmctl.cli.chaos import chaos
from marmctl.cli.context import CliContext


class EchoServer:
    """Echoes every datagram back to its sender; remembers the peers it saw."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.1)
        self.address = self.sock.getsockname()
        self.peers: set[tuple[str, int]] = set()
        self.received = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(65535)
            except TimeoutError:
                continue
            except OSError:
                return
            self.received += 1
            self.peers.add(addr)
            self.sock.sendto(data, addr)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.sock.close()


@pytest.fixture
def echo() -> Iterator[EchoServer]:
    server = EchoServer()
    yield server
    server.close()


@contextlib.contextmanager
def client(timeout_s: float = 0.05) -> Iterator[socket.socket]:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(timeout_s)
    try:
        yield sock
    finally:
        sock.close()


class Collector:
    """Receives on a socket in a thread (the socket buffer never overflows)."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.got: list[bytes] = []
        self.last = time.monotonic()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self.got.append(self.sock.recv(65535))
                self.last = time.monotonic()
            except TimeoutError:
                continue
            except OSError:
                return

    def wait_quiet(self, quiet_s: float = 0.2, max_s: float = 5.0) -> list[bytes]:
        """Wait until nothing arrived for ``quiet_s`` (at most ``max_s``)."""
        end = time.monotonic() + max_s
        while time.monotonic() < end and time.monotonic() - self.last < quiet_s:
            time.sleep(0.02)
        self._stop.set()
        self._thread.join(timeout=2)
        return self.got


def settled(proxy: ChaosProxy, max_s: float = 1.0) -> dict[str, object]:
    """The counters once the proxy's threads stopped changing them (a reply can reach the
    client before the proxy counted its own send)."""
    end = time.monotonic() + max_s
    last = proxy.counters()
    while time.monotonic() < end:
        time.sleep(0.02)
        now = proxy.counters()
        if now == last:
            break
        last = now
    return last


def test_clean_proxy_forwards_both_ways(echo: EchoServer) -> None:
    with ChaosProxy(echo.address, "clean") as proxy, client() as sock:
        for i in range(200):
            sock.sendto(b"%d" % i, proxy.address)
            assert sock.recv(100) == b"%d" % i
        c = settled(proxy)
        up, down = c["up"], c["down"]
        assert isinstance(up, dict) and isinstance(down, dict)
        assert up["offered"] == up["sent"] == 200 and down["sent"] == 200
        assert up["dropped"] == down["dropped"] == 0 and c["clients"] == 1


def test_each_client_gets_its_own_upstream_address(echo: EchoServer) -> None:
    with ChaosProxy(echo.address) as proxy, client() as a, client() as b:
        a.sendto(b"from a", proxy.address)
        b.sendto(b"from b", proxy.address)
        assert a.recv(100) == b"from a" and b.recv(100) == b"from b"
        assert len(echo.peers) == 2 and len(proxy.clients) == 2


def test_loss_is_applied_and_counted(echo: EchoServer) -> None:
    n = 2000
    with ChaosProxy(echo.address, ChaosProfile(loss=0.2), profile_down="clean",
                    seed=5) as proxy, client(0.05) as sock:
        rx = Collector(sock)
        for i in range(n):
            sock.sendto(b"x", proxy.address)
            if i % 20 == 19:
                time.sleep(0.001)  # paced: no socket buffer overflows anywhere
        got = len(rx.wait_quiet())
        c = settled(proxy)["up"]
        assert isinstance(c, dict)
        assert c["offered"] == n and 0.15 * n < c["dropped_loss"] < 0.25 * n
        assert got == n - c["dropped_loss"]


def test_delay_and_jitter_bound_the_round_trip(echo: EchoServer) -> None:
    with ChaosProxy(echo.address, ChaosProfile(delay_s=0.010, jitter_s=0.004)) as proxy, \
            client(0.5) as sock:
        rtts = []
        for _ in range(30):
            t0 = time.perf_counter()
            sock.sendto(b"ping", proxy.address)
            assert sock.recv(100) == b"ping"
            rtts.append(time.perf_counter() - t0)
        assert min(rtts) >= 0.020  # 10 ms each way at least
        assert sorted(rtts)[len(rtts) // 2] < 0.060  # 20-28 ms plus scheduling (busy CI)


def test_duplication_and_reordering_are_observed(echo: EchoServer) -> None:
    prof = ChaosProfile(duplicate=0.2, reorder=0.2, reorder_s=0.01)
    with ChaosProxy(echo.address, prof, profile_down="clean", seed=2) as proxy, \
            client(0.05) as sock:
        rx = Collector(sock)
        n = 300
        for i in range(n):
            sock.sendto(i.to_bytes(2, "big"), proxy.address)
            time.sleep(0.0005)
        got = [int.from_bytes(d, "big") for d in rx.wait_quiet()]
        c = settled(proxy)["up"]
        assert isinstance(c, dict)
        assert len(got) == n + c["duplicated"] and c["duplicated"] > 20
        assert set(got) == set(range(n))
        assert any(b < a for a, b in itertools.pairwise(got))  # reordered
        assert c["held_back"] > 20


def test_outage_drops_everything_for_its_duration(echo: EchoServer) -> None:
    with ChaosProxy(echo.address) as proxy, client(0.02) as sock:
        proxy.outage(0.3)
        sock.sendto(b"lost", proxy.address)
        with pytest.raises(TimeoutError):
            sock.recv(100)
        time.sleep(0.35)
        sock.sendto(b"back", proxy.address)
        sock.settimeout(0.5)
        assert sock.recv(100) == b"back"
        c = proxy.counters()["up"]
        assert isinstance(c, dict) and c["dropped_outage"] == 1


def test_profile_can_change_while_running(echo: EchoServer) -> None:
    with ChaosProxy(echo.address) as proxy, client(0.05) as sock:
        proxy.set_profile(ChaosProfile(loss=1.0), "down")
        sock.sendto(b"a", proxy.address)
        with pytest.raises(TimeoutError):
            sock.recv(100)
        assert proxy.profile("down").loss == 1.0 and proxy.profile("up").loss == 0.0
        proxy.set_profile("clean")
        sock.sendto(b"b", proxy.address)
        assert sock.recv(100) == b"b"
        with pytest.raises(ValueError):
            proxy.outage(1.0, "sideways")  # type: ignore[arg-type]


def test_server_gone_is_counted_not_raised() -> None:
    dead = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    dead.bind(("127.0.0.1", 0))
    addr = dead.getsockname()
    dead.close()  # nothing listens there: ICMP port unreachable
    with ChaosProxy(addr) as proxy, client(0.05) as sock:
        for _ in range(5):
            sock.sendto(b"x", proxy.address)
            time.sleep(0.01)
        time.sleep(0.05)
        c = proxy.counters()
        up = c["up"]
        assert isinstance(up, dict) and up["offered"] == 5
    proxy.stop()  # idempotent


def test_cli_runs_for_a_duration_and_prints_counters(echo: EchoServer) -> None:
    runner = CliRunner()
    port = _free_port()
    result: dict[str, object] = {}

    def run() -> None:
        r = runner.invoke(chaos, ["--listen", str(port), "--upstream",
                                  f"{echo.address[0]}:{echo.address[1]}", "--profile",
                                  "lossy5", "--loss", "0", "--duration-s", "3.0"],
                          obj=CliContext(json=True))
        result["r"] = r

    t = threading.Thread(target=run)
    t.start()
    with client(0.2) as sock:
        deadline = time.monotonic() + 2.5  # the proxy binds when the command has started
        answered = 0
        while time.monotonic() < deadline and answered < 3:
            sock.sendto(b"hello", ("127.0.0.1", port))
            with contextlib.suppress(TimeoutError):
                answered += sock.recv(100) == b"hello"
    t.join(timeout=10)
    r = result["r"]
    assert r.exit_code == 0, r.output  # type: ignore[attr-defined]
    doc = json.loads(r.stdout)  # type: ignore[attr-defined]
    assert doc["profile"]["loss"] == 0 and doc["profile"]["jitter_s"] == 0.001
    assert doc["counters"]["up"]["offered"] >= answered >= 1


def test_cli_refuses_bad_arguments() -> None:
    runner = CliRunner()
    r = runner.invoke(chaos, ["--listen", "0", "--upstream", "nohostport"], obj=CliContext())
    assert r.exit_code == 2 and "HOST:PORT" in r.output
    r = runner.invoke(chaos, ["--listen", "0", "--upstream", "127.0.0.1:1", "--profile",
                              "nope"], obj=CliContext())
    assert r.exit_code == 2
    r = runner.invoke(chaos, ["--listen", "0", "--upstream", "127.0.0.1:1", "--loss", "2"],
                      obj=CliContext())
    assert r.exit_code == 2


def _free_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = int(s.getsockname()[1])
    s.close()
    return port

"""Discovery: which nodes are on the bus, who they are, and how that matches the config.

Theory of operation
-------------------
:class:`Discovery` combines what the bus volunteers and what it answers:

* *listening*: the master's heartbeat consumer records every boot-up and heartbeat
  (CAN id 0x700 + id) from any node id, before and during discovery;
* *scanning*: SDO expedited uploads sent in parallel, one round per object, not one
  transfer after another: round 1 asks 0x1000 (device type) of **every** node id
  1..127 at once — the configured ones must answer, any other answer is an unexpected
  node — and waits until all configured nodes answered (plus a short probe window for
  the others) or the response timeout; rounds 2–5 ask 0x1018:1..4 (vendor, product,
  revision, serial) of the nodes that answered, waiting only for them. A whole
  discovery of the MARM takes five bus round trips plus the probe window (~0.1–0.2 s).

Each configured node is then matched to its EDS: device type, vendor id and product
code must equal the EDS defaults (``[1000]``, ``[1018sub1..2]``); a revision difference
is a warning. Unexpected nodes are matched against every EDS the configuration uses,
so the report can say "node 99 identifies as a drive (marm_drive.eds)". The result is a
:class:`DiscoveryReport` with found / missing / mismatched / unexpected entries and a
plain-text rendering; :meth:`DiscoveryReport.raise_for_problems` turns problems into
:class:`~marmctl.errors.DiscoveryError`.
"""

from __future__ import annotations

import struct
import threading
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from marmctl.config import NodeConfig
from marmctl.errors import DiscoveryError
from marmctl.master.heartbeat import HeartbeatConsumer, NmtState
from marmctl.master.network import MasterNetwork
from marmctl.od.dictionary import EdsDictionary, Identity
from marmctl.od.tables import abort_text

__all__ = [
    "Discovery",
    "DiscoveryReport",
    "FoundNode",
    "MismatchedNode",
    "MissingNode",
    "NodeIdentity",
    "UnexpectedNode",
    "parallel_upload",
]

_UPLOAD_REQUEST = struct.Struct("<BHB4x")
_RESPONSE = struct.Struct("<BHB")


@dataclass(frozen=True)
class NodeIdentity:
    """What a node answered for 0x1000 and 0x1018:1..4 (``None``: no answer/abort)."""

    device_type: int | None
    vendor_id: int | None
    product_code: int | None
    revision: int | None
    serial: int | None

    def text(self) -> str:
        """``device type 0x00020192, vendor 0x4D41524D, product 0x00010402, ...``."""

        def h(v: int | None) -> str:
            return "?" if v is None else f"0x{v:08X}"

        return (f"device type {h(self.device_type)}, vendor {h(self.vendor_id)}, "
                f"product {h(self.product_code)}, revision {h(self.revision)}, "
                f"serial {h(self.serial)}")


def _identity_text(identity: Identity) -> str:
    return (f"device type 0x{identity.device_type:08X}, vendor 0x{identity.vendor_id:08X}, "
            f"product 0x{identity.product_code:08X}, revision 0x{identity.revision:08X}")


@dataclass(frozen=True)
class FoundNode:
    """A configured node that answered with the identity of its EDS."""

    node_id: int
    name: str
    device_class: str
    eds: str
    identity: NodeIdentity
    nmt_state: NmtState | None
    warnings: tuple[str, ...] = ()


@dataclass(frozen=True)
class MissingNode:
    """A configured node that did not answer."""

    node_id: int
    name: str
    device_class: str
    eds: str
    reason: str


@dataclass(frozen=True)
class MismatchedNode:
    """A configured node whose identity does not match its configured EDS."""

    node_id: int
    name: str
    device_class: str
    eds: str
    expected: Identity
    actual: NodeIdentity
    differences: tuple[str, ...]
    matches: str | None  #: "ft6 (marm_ft6.eds)" when it matches another configured EDS


@dataclass(frozen=True)
class UnexpectedNode:
    """A node id on the bus that the configuration does not list."""

    node_id: int
    identity: NodeIdentity | None
    seen_via: str  #: "SDO", "heartbeat" or "boot-up"
    matches: str | None  #: "drive (marm_drive.eds)" when its identity matches one


@dataclass
class DiscoveryReport:
    """The outcome of a discovery."""

    found: list[FoundNode] = field(default_factory=list)
    missing: list[MissingNode] = field(default_factory=list)
    mismatched: list[MismatchedNode] = field(default_factory=list)
    unexpected: list[UnexpectedNode] = field(default_factory=list)
    elapsed_s: float = 0.0

    @property
    def ok(self) -> bool:
        """True when every configured node was found and nothing else is on the bus."""
        return not (self.missing or self.mismatched or self.unexpected)

    def problems(self) -> list[str]:
        """One line per problem (empty when :attr:`ok`)."""
        lines = []
        for m in self.missing:
            lines.append(f"missing: node {m.node_id} ({m.name}, {m.device_class}, {m.eds}): "
                         f"{m.reason}")
        for mm in self.mismatched:
            also = f"; it matches {mm.matches}" if mm.matches else ""
            lines.append(
                f"mismatched: node {mm.node_id} ({mm.name}) is configured as "
                f"{mm.device_class} ({mm.eds}: {_identity_text(mm.expected)}) but answers "
                f"{'; '.join(mm.differences)}{also}"
            )
        for u in self.unexpected:
            who = u.identity.text() if u.identity else "no identity (no SDO answer)"
            match = f", identifies as {u.matches}" if u.matches else ""
            lines.append(f"unexpected: node {u.node_id} (seen via {u.seen_via}): {who}{match}")
        for f in self.found:
            for warning in f.warnings:
                lines.append(f"warning: node {f.node_id} ({f.name}): {warning}")
        return lines

    def text(self) -> str:
        """A human-readable report: summary line, found nodes, then the problems."""
        head = (f"discovery: {len(self.found)} found, {len(self.missing)} missing, "
                f"{len(self.mismatched)} mismatched, {len(self.unexpected)} unexpected "
                f"in {self.elapsed_s * 1000:.0f} ms")
        lines = [head]
        for f in self.found:
            state = f.nmt_state.name if f.nmt_state is not None else "no heartbeat yet"
            lines.append(f"  node {f.node_id:3d} {f.name:<16} {f.device_class:<11} {f.eds:<22}"
                         f" serial 0x{(f.identity.serial or 0):08X} {state}")
        lines += [f"  {p}" for p in self.problems()]
        return "\n".join(lines)

    def as_dict(self) -> dict[str, Any]:
        """A JSON-friendly dict (for ``--json``)."""

        def ident(i: NodeIdentity | None) -> dict[str, int | None] | None:
            if i is None:
                return None
            return {"device_type": i.device_type, "vendor_id": i.vendor_id,
                    "product_code": i.product_code, "revision": i.revision,
                    "serial": i.serial}

        return {
            "ok": self.ok,
            "elapsed_s": self.elapsed_s,
            "found": [{"node_id": f.node_id, "name": f.name, "device_class": f.device_class,
                       "eds": f.eds, "identity": ident(f.identity),
                       "nmt_state": f.nmt_state.name if f.nmt_state else None,
                       "warnings": list(f.warnings)} for f in self.found],
            "missing": [{"node_id": m.node_id, "name": m.name, "device_class": m.device_class,
                         "eds": m.eds, "reason": m.reason} for m in self.missing],
            "mismatched": [{"node_id": m.node_id, "name": m.name,
                            "device_class": m.device_class, "eds": m.eds,
                            "differences": list(m.differences), "matches": m.matches,
                            "identity": ident(m.actual)} for m in self.mismatched],
            "unexpected": [{"node_id": u.node_id, "seen_via": u.seen_via,
                            "matches": u.matches, "identity": ident(u.identity)}
                           for u in self.unexpected],
            "problems": self.problems(),
        }

    def raise_for_problems(self) -> None:
        """:raises DiscoveryError: the report has missing, mismatched or unexpected nodes
        (the message lists them; ``.report`` is this report)."""
        if not self.ok:
            raise DiscoveryError("the bus does not match the configuration:\n  "
                                 + "\n  ".join(self.problems()), report=self)


# --- parallel expedited uploads ----------------------------------------------------

#: result of one upload: bytes (value), int (abort code) or None (no answer)
UploadResult = bytes | int | None


def parallel_upload(
    network: MasterNetwork,
    requests: Mapping[int, tuple[int, int]],
    timeout_s: float,
    must_answer: Iterable[int] | None = None,
    min_wait_s: float = 0.0,
) -> dict[int, UploadResult]:
    """Send one expedited SDO upload request to each node at once and collect answers.

    :param requests: node id -> (index, sub).
    :param must_answer: stop waiting (after ``min_wait_s``) once these nodes answered;
        default: all requested nodes.
    :return: node id -> bytes (expedited value), int (abort code) or ``None`` (no answer,
        or a segmented answer, which this fast path does not follow).
    :raises can.CanError: the requests could not be sent.
    """
    results: dict[int, UploadResult] = {}
    answered: set[int] = set()
    wanted = set(requests if must_answer is None else must_answer)
    done = threading.Event()
    lock = threading.Lock()

    def make_callback(node_id: int, index: int, sub: int) -> Any:
        def on_response(can_id: int, data: bytearray, timestamp: float) -> None:
            if len(data) < 8:
                return
            command, r_index, r_sub = _RESPONSE.unpack_from(data)
            if (r_index, r_sub) != (index, sub):
                return
            value: UploadResult
            if command == 0x80:
                value = struct.unpack_from("<I", data, 4)[0]
            elif command & 0xE0 == 0x40 and command & 0x02:
                size = 4 - ((command >> 2) & 0x3) if command & 0x01 else 4
                value = bytes(data[4:4 + size])
            else:
                value = None  # segmented: not followed here
            with lock:
                results[node_id] = value
                answered.add(node_id)
                if answered >= wanted:
                    done.set()

        return on_response

    callbacks = {n: make_callback(n, i, s) for n, (i, s) in requests.items()}
    for node_id, callback in callbacks.items():
        network.subscribe(0x580 + node_id, callback)
    try:
        msgs = [network.make_message(0x600 + n, _UPLOAD_REQUEST.pack(0x40, i, s))
                for n, (i, s) in requests.items()]
        started = time.monotonic()
        network.send_batch(msgs)
        if not wanted:
            done.set()
        done.wait(timeout_s)
        remaining = min_wait_s - (time.monotonic() - started)
        if remaining > 0:
            time.sleep(remaining)
    finally:
        for node_id, callback in callbacks.items():
            network.unsubscribe(0x580 + node_id, callback)
    with lock:
        return {n: results.get(n) for n in requests}


def _u32(value: UploadResult) -> int | None:
    if isinstance(value, bytes) and len(value) >= 4:
        return int(struct.unpack_from("<I", value)[0])
    return None


def _why(value: UploadResult, what: str, timeout_s: float) -> str:
    if value is None:
        return f"no SDO answer for {what} within {timeout_s:g} s"
    if isinstance(value, int):
        return f"{what}: SDO abort 0x{value:08X} {abort_text(value)}"
    return f"{what}: unexpected answer {value.hex()}"


class Discovery:
    """Scan the bus and match the nodes to the configuration.

    :param network: the master's network (receiver thread running).
    :param heartbeat: the master's heartbeat consumer (boot-ups/heartbeats seen).
    :param nodes: the configured nodes.
    :param dictionaries: node id -> its EDS model.
    """

    def __init__(
        self,
        network: MasterNetwork,
        heartbeat: HeartbeatConsumer,
        nodes: Sequence[NodeConfig],
        dictionaries: Mapping[int, EdsDictionary],
    ) -> None:
        self.network = network
        self.heartbeat = heartbeat
        self.nodes = list(nodes)
        self.dictionaries = dict(dictionaries)

    def _eds_by_identity(self) -> list[tuple[str, str, Identity]]:
        seen: dict[str, tuple[str, str, Identity]] = {}
        for node in self.nodes:
            od = self.dictionaries[node.node_id]
            if od.identity is not None and od.file_name not in seen:
                seen[od.file_name] = (node.device_class.value, od.file_name, od.identity)
        return list(seen.values())

    def _match_any(self, identity: NodeIdentity) -> str | None:
        for device_class, file_name, expected in self._eds_by_identity():
            if (identity.device_type, identity.vendor_id, identity.product_code) == (
                expected.device_type, expected.vendor_id, expected.product_code
            ):
                return f"{device_class} ({file_name})"
        return None

    def run(
        self,
        timeout_s: float = 0.3,
        probe_window_s: float = 0.1,
        scan_unconfigured: bool = True,
        listen_s: float = 0.0,
    ) -> DiscoveryReport:
        """Discover the nodes.

        :param timeout_s: how long to wait for the configured nodes' answers per round.
        :param probe_window_s: how long unconfigured node ids get to answer round 1.
        :param scan_unconfigured: also probe the node ids the configuration does not list.
        :param listen_s: listen for boot-ups/heartbeats this long before scanning (e.g.
            after an NMT reset).
        :raises can.CanError: the requests could not be sent.
        """
        started = time.monotonic()
        if listen_s > 0:
            time.sleep(listen_s)
        configured = {n.node_id: n for n in self.nodes}
        ids = range(1, 128) if scan_unconfigured else sorted(configured)
        round1 = parallel_upload(
            self.network, {n: (0x1000, 0) for n in ids}, timeout_s,
            must_answer=configured, min_wait_s=probe_window_s if scan_unconfigured else 0.0,
        )
        responders = [n for n, v in round1.items() if isinstance(v, bytes)]
        answers: dict[int, list[UploadResult]] = {n: [round1[n]] for n in responders}
        for sub in (1, 2, 3, 4):
            if not responders:
                break
            result = parallel_upload(self.network, {n: (0x1018, sub) for n in responders},
                                     timeout_s)
            for n in responders:
                answers[n].append(result[n])

        report = DiscoveryReport()
        for node_id, node in configured.items():
            od = self.dictionaries[node_id]
            cls = node.device_class.value
            first = round1.get(node_id)
            if not isinstance(first, bytes):
                reason = _why(first, "0x1000 Device type", timeout_s)
                last = self.heartbeat.last_seen(node_id)
                if last is not None:
                    reason += f" (last heartbeat {time.monotonic() - last:.1f} s ago)"
                report.missing.append(MissingNode(node_id, node.name, cls, od.file_name,
                                                  reason))
                continue
            values = answers[node_id]
            identity = NodeIdentity(*(_u32(v) for v in values))
            expected = od.identity
            if not node.check_identity:  # the topology says: any device is this node
                report.found.append(FoundNode(node_id, node.name, cls, od.file_name,
                                              identity, self.heartbeat.state(node_id), ()))
                continue
            if expected is None:
                report.missing.append(MissingNode(node_id, node.name, cls, od.file_name,
                                                  f"{od.file_name} has no identity objects"))
                continue
            differences = []
            labels = ("0x1000 Device type", "0x1018:1 Vendor-ID", "0x1018:2 Product code")
            wants = (expected.device_type, expected.vendor_id, expected.product_code)
            haves = (identity.device_type, identity.vendor_id, identity.product_code)
            for label, want, have, raw in zip(labels, wants, haves, values, strict=False):
                if have is None:
                    differences.append(_why(raw, label, timeout_s))
                elif have != want:
                    differences.append(f"{label} 0x{have:08X} (EDS: 0x{want:08X})")
            if differences:
                report.mismatched.append(MismatchedNode(
                    node_id, node.name, cls, od.file_name, expected, identity,
                    tuple(differences), self._match_any(identity),
                ))
                continue
            warnings = []
            if identity.revision is None:
                warnings.append(_why(values[3], "0x1018:3 Revision number", timeout_s))
            elif identity.revision != expected.revision:
                warnings.append(f"revision 0x{identity.revision:08X} differs from "
                                f"{od.file_name} (0x{expected.revision:08X})")
            if identity.serial is None:
                warnings.append(_why(values[4], "0x1018:4 Serial number", timeout_s))
            report.found.append(FoundNode(node_id, node.name, cls, od.file_name, identity,
                                          self.heartbeat.state(node_id), tuple(warnings)))

        for node_id in responders:
            if node_id in configured:
                continue
            identity = NodeIdentity(*(_u32(v) for v in answers[node_id]))
            report.unexpected.append(UnexpectedNode(node_id, identity, "SDO",
                                                    self._match_any(identity)))
        for node_id in self.heartbeat.seen_ids():
            if node_id in configured or node_id in responders:
                continue
            state = self.heartbeat.state(node_id)
            via = "boot-up" if state is NmtState.INITIALISING else "heartbeat"
            report.unexpected.append(UnexpectedNode(node_id, None, via, None))
        report.unexpected.sort(key=lambda u: u.node_id)
        report.elapsed_s = time.monotonic() - started
        return report


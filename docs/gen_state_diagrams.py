#!/usr/bin/env python3
"""Regenerate the generated sections of ``docs/protocol.md`` from the code.

Between ``<!-- BEGIN GENERATED: name -->`` and ``<!-- END GENERATED: name -->`` markers:

* ``states``   — both state machines (Mermaid + full matrices) from ``states.py``;
* ``bodies``   — every message body: keys, wire types, constraints, from the field specs
  of ``messages.py`` (the notes are the ``#:`` comments next to the fields);
* ``enums``    — every enum with its values;
* ``records``  — the packed record layouts of the cyclic messages;
* ``examples`` — annotated hex dumps of real datagrams produced by the sessions;
* ``categories`` — the rejection categories (``RejectCategory``) with their causes.

Usage: ``python docs/gen_state_diagrams.py`` rewrites the file; ``--check`` exits 1 when
it is stale (``tests/protocol/test_states.py`` runs the check).
"""

from __future__ import annotations

import dataclasses
import enum
import inspect
import re
import struct
import sys
from pathlib import Path
from typing import Any, get_type_hints

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from marmctl.protocol import codec as c  # noqa: E402
from marmctl.protocol import messages as m  # noqa: E402
from marmctl.protocol import session as s  # noqa: E402
from marmctl.protocol import states  # noqa: E402
from marmctl.protocol.auth import HmacAuthenticator  # noqa: E402

DOC = ROOT / "docs" / "protocol.md"
_MARK = re.compile(r"(<!-- BEGIN GENERATED: (\w+) -->\n)(.*?)(<!-- END GENERATED: \2 -->)",
                   re.S)


# --- comments next to fields, enum members and dtype entries ----------------------------


def _comments(obj: Any) -> dict[str, str]:
    """``name -> text`` of the ``#:`` comments in a class body (fields, members): on the
    same line, or on the lines just before."""
    out = {}
    pending: list[str] = []
    for line in inspect.getsource(obj).splitlines():
        cm = re.match(r"\s+#:\s*(.*)$", line)
        if cm:
            pending.append(cm.group(1).strip())
            continue
        mm = re.match(r"\s+(\w+)\s*(?::[^=#]*)?(?:=[^#]*)?(?:#:\s*(.*))?$", line)
        if mm and (mm.group(2) or pending):
            out[mm.group(1)] = _md(mm.group(2).strip() if mm.group(2) else " ".join(pending))
        pending = []
    return out


def _md(text: str) -> str:
    """Sphinx markup -> Markdown."""
    text = re.sub(r":\w+:`~?([\w.]+)`", lambda mm: f"`{mm.group(1).split('.')[-1]}`", text)
    return re.sub(r"``([^`]+)``", r"`\1`", text).replace("|", "\\|")


def _dtype_comments() -> dict[str, dict[str, str]]:
    """dtype constant name -> field -> the ``#`` comment of its entry."""
    src = inspect.getsource(m)
    out: dict[str, dict[str, str]] = {}
    for mm in re.finditer(r"^(\w+_DTYPE): np\.dtype\[np\.void\] = np\.dtype\(\[\n(.*?)\n\]\)",
                          src, re.S | re.M):
        notes = {}
        for line in mm.group(2).splitlines():
            fm = re.match(r'\s+\("(\w+)".*?#\s*(.*)$', line)
            if fm:
                notes[fm.group(1)] = fm.group(2).strip()
        out[mm.group(1)] = notes
    return out


def _doc(obj: Any) -> str:
    text = inspect.getdoc(obj) or ""
    return _md(" ".join(text.split("\n\n")[0].split()))


# --- wire types ------------------------------------------------------------------------

_UINTS = {0xFF: "uint8", 0xFFFF: "uint16", 0xFFFF_FFFF: "uint32",
          0xFFFF_FFFF_FFFF_FFFF: "uint64"}
_DTYPE_NAMES = {m.MOTOR_REF_DTYPE: "MOTOR_REF", m.MOTOR_STATUS_DTYPE: "MOTOR_STATUS",
                m.FT6_DTYPE: "FT6", m.IMU_DTYPE: "IMU", m.POWER_DTYPE: "POWER"}


def _num(x: float) -> str:
    return f"{x:g}"


def _wire(spec: Any) -> str:
    if isinstance(spec, type):
        if issubclass(spec, enum.Enum):
            return f"int: {spec.__name__}"
        return f"map: {spec.__name__}"
    if isinstance(spec, m.IntS):
        if spec.lo == 0 and spec.hi in _UINTS:
            return _UINTS[spec.hi]
        return f"int {spec.lo}..{spec.hi}"
    if isinstance(spec, m.FloatS):
        parts = ["float"]
        if spec.finite:
            parts.append("finite")
        if spec.lo is not None and spec.hi is not None:
            parts.append(f"{_num(spec.lo)}..{_num(spec.hi)}")
        elif spec.lo is not None:
            parts.append(f">= {_num(spec.lo)}")
        return ", ".join(parts)
    if isinstance(spec, m.BoolS):
        return "bool"
    if isinstance(spec, m.StrS):
        return f"str, {spec.min_len}..{spec.max_len} chars" if spec.min_len else \
            f"str, <= {spec.max_len} chars"
    if isinstance(spec, m.EnumS):
        if spec.only:
            return f"int: {spec.enum.__name__}, one of {', '.join(map(str, spec.only))}"
        return f"int: {spec.enum.__name__}"
    if isinstance(spec, m.SeqS):
        n = f"{spec.min_len}..{spec.max_len}" if spec.min_len != spec.max_len else \
            str(spec.max_len)
        u = ", no repeats" if spec.unique else ""
        return f"array of {n} × ({_wire(spec.item)}){u}"
    if isinstance(spec, m.OptS):
        return f"{_wire(spec.item)}, or nil"
    if isinstance(spec, m.ScalarS):
        return "int, float" + (" (finite)" if spec.finite else "") + \
            f", bool, str or bin (<= {spec.max_len})"
    if isinstance(spec, m.FloatMapS):
        return f"map of str (1..32 chars) → float (finite), <= {spec.max_entries} entries"
    if isinstance(spec, m.RecordsS):
        return (f"bin: {spec.min_records}..{spec.max_records} records of "
                f"{_DTYPE_NAMES[spec.dtype]} ({spec.dtype.itemsize} bytes each)")
    if isinstance(spec, m.ReplyDataS):
        return "map or nil: see the reply data table"
    raise TypeError(spec)


def _fields_table(cls: type) -> list[str]:
    hints = get_type_hints(cls, include_extras=True)
    notes = _comments(cls)
    if not dataclasses.fields(cls):
        return ["Empty map (`80`)."]
    rows = ["| key | wire type | notes |", "|---|---|---|"]
    for f in dataclasses.fields(cls):
        spec = c._spec_of(hints[f.name])
        rows.append(f"| `{f.name}` | {_wire(spec)} | {notes.get(f.name, '')} |")
    return rows


def render_bodies() -> str:
    out: list[str] = []
    groups = [("Requests (client → server)", [t for t in m.MessageType if t.is_request]),
              ("Reply (server → client)", [m.MessageType.REPLY]),
              ("Streams (server → client)", [t for t in m.MessageType if t.is_stream])]
    nested: list[type] = []
    for title, types in groups:
        out += [f"#### {title}", ""]
        for t in types:
            cls = m.BODY_TYPES[t]
            out += [f"##### `{t.name}` = 0x{t.value:02X} — `{cls.__name__}`", "",
                    _doc(cls), "", *_fields_table(cls), ""]
            _collect(cls, nested)
    out += ["#### Reply data (the `data` of an ACK, by `cmd`)", "",
            "| cmd | data |", "|---|---|"]
    for t in m.MessageType:
        if t.is_request and t != m.MessageType.SET_MOTOR_REFS:
            typ = m.REPLY_DATA.get(t)
            out.append(f"| `{t.name}` | {f'map: `{typ.__name__}`' if typ else 'nil'} |")
    out += ["", "A NACK carries nil, except `SDO_ABORT` for SDO_READ/SDO_WRITE: the same "
            "`SdoReadReply`/`SdoWriteReply` with the per-object abort codes.", ""]
    for typ in m.REPLY_DATA.values():
        if typ is not None:
            _collect(typ, nested)
    out += ["#### Nested maps", ""]
    done = set()
    for cls in nested:
        if cls in done or cls in m.BODY_TYPES.values():
            continue
        done.add(cls)
        out += [f"##### `{cls.__name__}`", "", _doc(cls), "", *_fields_table(cls), ""]
    return "\n".join(out).rstrip() + "\n"


def _collect(spec: Any, acc: list[type]) -> None:
    if isinstance(spec, type) and dataclasses.is_dataclass(spec):
        if spec not in acc:
            acc.append(spec)
            hints = get_type_hints(spec, include_extras=True)
            for f in dataclasses.fields(spec):
                _collect(c._spec_of(hints[f.name]), acc)
    elif isinstance(spec, (m.SeqS, m.OptS)):
        _collect(spec.item, acc)


def render_enums() -> str:
    out = []
    for e in (m.MessageType, m.Status, states.ServerState, m.Role, m.ControlMode, m.RefFlag,
              m.AuxOp, m.BrakeStatus, m.NmtState, m.Cia402State, m.FaultBits, m.SafetyCause,
              m.FaultKind,
              m.SafetyAction, m.DeviceClass):
        notes = _comments(e)
        out += [f"#### `{e.__name__}`", "", _doc(e), "", "| value | name | notes |",
                "|---|---|---|"]
        for member in e:
            v = member.value
            shown = f"`{v!r}`" if isinstance(v, str) else (
                f"0x{v:04X}" if issubclass(e, enum.IntFlag) and e is m.FaultBits else
                f"0x{v:02X}" if e in (m.ControlMode, m.MessageType, m.NmtState) else str(v))
            note = notes.get(str(member.name), "")
            out.append(f"| {shown} | `{member.name}` | {note} |")
        out.append("")
    return "\n".join(out).rstrip() + "\n"


def render_categories() -> str:
    notes = _comments(c.RejectCategory)
    out = ["| category | counted by | cause |", "|---|---|---|"]
    for member in c.RejectCategory:
        by = ("decoder" if member in c.DECODE_CATEGORIES else
              "link" if member is c.RejectCategory.SOCKET_OVERFLOW else "session")
        out.append(f"| `{member.value}` | {by} | {notes.get(member.name, '')} |")
    return "\n".join(out) + "\n"


def render_records() -> str:
    notes = _dtype_comments()
    out = []
    for const, dtype in (("MOTOR_REF_DTYPE", m.MOTOR_REF_DTYPE),
                         ("MOTOR_STATUS_DTYPE", m.MOTOR_STATUS_DTYPE),
                         ("FT6_DTYPE", m.FT6_DTYPE), ("IMU_DTYPE", m.IMU_DTYPE),
                         ("POWER_DTYPE", m.POWER_DTYPE)):
        out += [f"#### {_DTYPE_NAMES[dtype]} record — {dtype.itemsize} bytes", "",
                "| offset | field | type | notes |", "|---|---|---|---|"]
        assert dtype.fields is not None
        for name in dtype.names or ():
            sub, off = dtype.fields[name][:2]
            base = sub.base if sub.shape else sub
            kind = {"u": "uint", "i": "int", "f": "float"}[base.kind] + str(base.itemsize * 8)
            typ = f"{kind}[{sub.shape[0]}]" if sub.shape else kind
            out.append(f"| {off} | `{name}` | {typ} | {notes[const].get(name, '')} |")
        out += ["", f"numpy: `np.dtype({dtype.descr!r})`".replace("'", '"'), ""]
    return "\n".join(out).rstrip() + "\n"


# --- annotated hex dumps ---------------------------------------------------------------

_ENV = ["version", "msg_type", "seq", "timestamp_s", "session_id", "body", "auth_tag"]


class _Dump:
    def __init__(self, data: bytes) -> None:
        self.data = data
        self.lines: list[str] = []
        signed = data[-18:-16] == b"\xc4\x10"  # the signed example's 16-byte tag
        reader = c.Codec(HmacAuthenticator(EXAMPLE_KEY, replay_protection=False)
                         if signed else None)
        self.msg_type = reader.decode(data).msg_type

    def line(self, start: int, end: int, text: str) -> None:
        raw = self.data[start:end]
        shown = " ".join(f"{b:02x}" for b in raw[:10]) + (" …" if len(raw) > 10 else "")
        self.lines.append(f"{start:04x}  {shown:<32} {text}")

    def value(self, pos: int, path: str, records: Any = None) -> int:
        d, b = self.data, self.data[pos]
        if b <= 0x7F or b >= 0xE0:
            v = b if b <= 0x7F else b - 0x100
            self.line(pos, pos + 1, f"{path} = {v}{_meaning(path, v)}")
            return pos + 1
        if 0x80 <= b <= 0x8F or b == 0xDE:
            n, hdr = (b & 0x0F, 1) if b <= 0x8F else (struct.unpack(">H", d[pos + 1:pos + 3])[0], 3)
            self.line(pos, pos + hdr, f"{path}: map of {n}")
            pos += hdr
            for _ in range(n):
                key_start = pos
                key, pos = _str_at(d, pos)
                self.line(key_start, pos, f'  key "{key}"')
                pos = self.value(pos, f"{path}.{key}" if path else key)
            return pos
        if 0x90 <= b <= 0x9F or b == 0xDC:
            n, hdr = (b & 0x0F, 1) if b <= 0x9F else (struct.unpack(">H", d[pos + 1:pos + 3])[0], 3)
            top = path == ""
            self.line(pos, pos + hdr, "envelope: array of 7" if top else f"{path}: array of {n}")
            pos += hdr
            for i in range(n):
                pos = self.value(pos, f"[{i}] {_ENV[i]}" if top else f"{path}[{i}]")
            return pos
        if 0xA0 <= b <= 0xBF or b == 0xD9:
            start = pos
            text, pos = _str_at(d, pos)
            self.line(start, pos, f'{path} = "{text}"')
            return pos
        fixed = {0xC0: (1, "nil"), 0xC2: (1, "false"), 0xC3: (1, "true")}
        if b in fixed:
            self.line(pos, pos + 1, f"{path} = {fixed[b][1]}")
            return pos + 1
        if b == 0xC4:
            n = d[pos + 1]
            self.line(pos, pos + 2, f"{path}: bin 8 of {n} bytes")
            if n and path.endswith("records"):
                self.records(pos + 2, n, path)
            if n and path.endswith("auth_tag"):
                self.line(pos + 2, pos + 2 + n, f"    the tag: HMAC-SHA256(key, bytes "
                                                f"0000..{pos - 1:04x})[:{n}]")
            return pos + 2 + n
        if b in (0xCA, 0xCB):
            size, fmt = (4, ">f") if b == 0xCA else (8, ">d")
            v = struct.unpack(fmt, d[pos + 1:pos + 1 + size])[0]
            self.line(pos, pos + 1 + size, f"{path} = {v!r} (float{size * 8})")
            return pos + 1 + size
        ints = {0xCC: (1, ">B"), 0xCD: (2, ">H"), 0xCE: (4, ">I"), 0xCF: (8, ">Q"),
                0xD0: (1, ">b"), 0xD1: (2, ">h"), 0xD2: (4, ">i"), 0xD3: (8, ">q")}
        if b in ints:
            size, fmt = ints[b]
            v = struct.unpack(fmt, d[pos + 1:pos + 1 + size])[0]
            self.line(pos, pos + 1 + size, f"{path} = {v}{_meaning(path, v)}")
            return pos + 1 + size
        raise ValueError(f"msgpack type 0x{b:02x} not used by the examples")

    def records(self, pos: int, n: int, path: str) -> None:
        dtype = m._STREAM_DTYPES[self.msg_type]
        assert dtype.fields is not None
        for r in range(n // dtype.itemsize):
            base = pos + r * dtype.itemsize
            for name in dtype.names or ():
                sub, off = dtype.fields[name][:2]
                raw = self.data[base + off:base + off + sub.itemsize]
                val = np.frombuffer(raw, dtype=sub.base if sub.shape else sub)
                shown = ", ".join(f"{x:g}" for x in val.tolist())
                extra = _meaning(name, int(val[0])) if val.dtype.kind == "u" else ""
                self.line(base + off, base + off + sub.itemsize,
                          f"    record {r} {name} = {shown}{extra}")


def _str_at(d: bytes, pos: int) -> tuple[str, int]:
    b = d[pos]
    if 0xA0 <= b <= 0xBF:
        n, hdr = b & 0x1F, 1
    else:
        n, hdr = d[pos + 1], 2
    return d[pos + hdr:pos + hdr + n].decode(), pos + hdr + n


_NAMES: dict[str, Any] = {
    "msg_type": m.MessageType, ".cmd": m.MessageType, ".status": m.Status,
    ".state": states.ServerState, ".role": m.Role, ".flags": m.RefFlag,
    "control_mode": m.ControlMode, "aux_op": m.AuxOp, "cia402_state": m.Cia402State,
    "brake_status": m.BrakeStatus, ".cause": m.SafetyCause, ".action": m.SafetyAction,
}


def _meaning(path: str, v: int) -> str:
    if re.search(r"\.allowed\[\d+\]$", path):
        return f" ({states.ServerState(v).name})"
    if path.endswith("session_id") or path.endswith("statusword"):
        return f" (0x{v:08X})" if v > 0xFFFF else f" (0x{v:04X})"
    for key, e in _NAMES.items():
        if path.endswith(key):
            try:
                return f" ({e(v).name})"
            except ValueError:
                return ""
    return ""


class _ExampleHandler:
    def handle_command(self, request: s.CommandRequest) -> s.CommandResult | None:
        return s.CommandResult.ok()

    def handle_references(self, refs: m.SetMotorRefs, peer: Any, now: float) -> str | None:
        return None


#: The key of the signed example: 32 bytes 00 01 .. 1f (a key file would hold its hex).
EXAMPLE_KEY = bytes(range(32))


def _signed_example() -> tuple[bytes, str]:
    """A PING signed with :data:`EXAMPLE_KEY` by the project's codec, and the text that
    says which bytes the tag covers and how it is computed."""
    import hashlib
    import hmac

    signer = c.Codec(authenticator=HmacAuthenticator(EXAMPLE_KEY))
    data = signer.encode(m.Ping(), seq=4, session_id=0x1A2B3C4D, timestamp_s=13.0)
    covered = data[:-18]  # everything before the tag's `c4 10` header
    digest = hmac.new(EXAMPLE_KEY, covered, hashlib.sha256).digest()
    assert data[-18:-16] == b"\xc4\x10" and data[-16:] == digest[:16]

    def hexed(raw: bytes) -> str:
        return " ".join(f"{b:02x}" for b in raw)

    text = "\n".join([
        f"The tag covers bytes 0x0000-0x{len(covered) - 1:04x}, the {len(covered)} bytes "
        "before the tag's own header `c4 10`: the array header and elements 0-5 exactly as "
        "sent. Key (a key file holding it would contain its 64 hex digits):",
        "",
        "```", hexed(EXAMPLE_KEY), "```", "",
        "HMAC-SHA256(key, those bytes), all 32 bytes; the tag is the first 16:",
        "",
        "```", hexed(digest), "```", "",
        "In Python, without this project: `hmac.new(key, datagram[:-18], "
        "hashlib.sha256).digest()[:16] == datagram[-16:]` (the tag is always the last 18 "
        "bytes of a signed datagram: `c4 10` and 16 tag bytes). A receiver checks the tag "
        "before it looks at anything else; the reply is signed the same way with the same "
        "key.",
    ])
    return data, text


def _examples() -> list[tuple[str, str, bytes, str]]:
    client = s.ClientSession(client_name="demo", client_version="1.0")
    server = s.ServerSession(_ExampleHandler(), server_version="example 1.0",
                             session_ids=lambda: 0x1A2B3C4D)
    peer = ("192.168.1.10", 50000)
    connect = client.connect(0.004, 12.5)
    (ack,) = [d for d in server.receive(connect.data, peer, 500.25) if isinstance(d, s.Datagram)]
    client.receive(ack.data, 12.6)
    nack_req = c.Codec().encode(m.StartMotors((m.MotorStart(11, m.ControlMode.POSITION,
                                                            (200, 0, 10, 0, 0)),)),
                                seq=2, session_id=0x1A2B3C4D, timestamp_s=12.7)
    (nack,) = [d for d in server.receive(nack_req, peer, 500.45) if isinstance(d, s.Datagram)]
    refs = m.SetMotorRefs(m.RefFlag.MULTI_REF, m.make_records(
        m.MOTOR_REF_DTYPE, 2, motor_id=(11, 12), control_mode=m.ControlMode.POSITION,
        position_ref_rad=(0.5, -0.25), gains=(200, 0, 10, 0, 0)))
    refs_bytes = c.Codec().encode(refs, seq=3, session_id=0x1A2B3C4D, timestamp_s=12.75)
    status = m.MotorStatus(1042, m.make_records(
        m.MOTOR_STATUS_DTYPE, 1, motor_id=11, statusword=0x0237, cia402_state=4,
        control_mode=0x3B, brake_status=1, link_position_rad=0.5, motor_position_rad=0.5,
        torque_Nm=1.25, current_A=0.25, motor_temperature_degC=31.5,
        board_temperature_degC=30.0, position_ref_fb_rad=0.5))
    status_bytes = c.Codec().encode(status, seq=7, session_id=0x1A2B3C4D, timestamp_s=500.5)
    # TAKEOVER: a second client takes control from the first (motors not started)
    other = s.ClientSession(client_name="gui", client_version="2.0")
    other_peer = ("192.168.1.20", 50001)
    take = other.takeover(0.002, 30.0)
    server2 = s.ServerSession(_ExampleHandler(), server_version="example 1.0",
                              session_ids=iter((0x1A2B3C4D, 0x5E6F7081)).__next__)
    (_ack1,) = [d for d in server2.receive(connect.data, peer, 600.0)
               if isinstance(d, s.Datagram)]
    out = server2.receive(take.data, other_peer, 600.5)
    notice = next(d for d in out if isinstance(d, s.Datagram) and d.peer == peer)
    take_ack = next(d for d in out if isinstance(d, s.Datagram) and d.peer == other_peer)
    # ... and a TAKEOVER refused while the new controller's motors run
    server2.receive(c.Codec().encode(m.GetSlavesDescription(), seq=2, session_id=0x5E6F7081,
                                     timestamp_s=30.1), other_peer, 600.6)
    server2.receive(c.Codec().encode(m.StartMotors((m.MotorStart(
        11, m.ControlMode.POSITION, (200, 0, 10, 0, 0)),)), seq=3, session_id=0x5E6F7081,
        timestamp_s=30.2), other_peer, 600.7)
    late = s.ClientSession(client_name="cli")
    late_take = late.takeover(0.004, 40.0)
    (refusal,) = [d for d in server2.receive(late_take.data, ("192.168.1.30", 50002), 601.0)
                  if isinstance(d, s.Datagram)]
    # a CONNECT refused for its period: no session was opened, the NACK carries id 0
    fast = s.ClientSession(client_name="fast").connect(0.001, 50.0)
    server3 = s.ServerSession(_ExampleHandler(), server_version="example 1.0",
                              session_ids=lambda: 0x1A2B3C4D)
    (connect_nack,) = [d for d in server3.receive(fast.data, ("192.168.1.40", 50003), 700.0)
                       if isinstance(d, s.Datagram)]
    signed, signed_text = _signed_example()
    return [
        ("CONNECT request (client → server)",
         "`ClientSession.connect(0.004, now=12.5)`: period 4 ms, session id 0 (none yet).",
         connect.data, ""),
        ("ACK of the CONNECT (server → client)",
         "`ServerSession.receive(...)` with a fixed session id 0x1A2B3C4D.", ack.data, ""),
        ("NACK: START_MOTORS in CONNECTED (server → client)",
         "`WRONG_STATE`, naming the current state and where the command is allowed.",
         nack.data, ""),
        ("SET_MOTOR_REFS with two motors (client → server)",
         "Streamed, not acknowledged; `records` is 2 × 44 bytes.", refs_bytes, ""),
        ("MOTOR_STATUS with one motor (server → client)", "`records` is 1 × 56 bytes.",
         status_bytes, ""),
        ("TAKEOVER request (client → server)",
         "`ClientSession.takeover(0.002, now=30.0)` from a second client, \"gui\", while "
         "\"demo\" controls the robot with its motors off; session id 0.", take.data, ""),
        ("SAFETY_EVENT CONTROL_TAKEN_OVER to the previous controller (server → client)",
         "Sent in the previous controller's session just before it ends.", notice.data, ""),
        ("ACK of the TAKEOVER (server → client)",
         "The new session id 0x5E6F7081; the server state is kept (CONNECTED here).",
         take_ack.data, ""),
        ("NACK: TAKEOVER while the motors are started (server → client)",
         "`WRONG_STATE` with the states where a TAKEOVER is granted; nothing changes.",
         refusal.data, ""),
        ("NACK: CONNECT with a period out of range (server → client)",
         "`OUT_OF_RANGE` for a 1 ms period; no session was opened, so the envelope's "
         "session id is 0 (as every NACK to a CONNECT or TAKEOVER).", connect_nack.data, ""),
        ("A signed PING (client → server)",
         "`Codec(authenticator=HmacAuthenticator(key)).encode(Ping(), seq=4, "
         "session_id=0x1A2B3C4D, timestamp_s=13.0)` with the example key below; the tag "
         "is `bin 8` of 16 bytes.", signed, signed_text),
    ]


def render_examples() -> str:
    out = []
    for title, note, data, after in _examples():
        dump = _Dump(data)
        end = dump.value(0, "")
        assert end == len(data)
        hexlines = [" ".join(f"{b:02x}" for b in data[i:i + 24])
                    for i in range(0, len(data), 24)]
        out += [f"#### {title}", "", f"{note} {len(data)} bytes:", "", "```", *hexlines,
                "```", "", "```",
                "off   bytes                            meaning", *dump.lines, "```", ""]
        if after:
            out += [after, ""]
    return "\n".join(out).rstrip() + "\n"


def render(text: str) -> str:
    """``text`` with every generated section brought up to date."""
    renderers = {"states": states.render_markdown, "bodies": render_bodies,
                 "enums": render_enums, "records": render_records,
                 "examples": render_examples, "categories": render_categories}
    seen = set()

    def sub(mm: re.Match[str]) -> str:
        name = mm.group(2)
        seen.add(name)
        return mm.group(1) + renderers[name]() + mm.group(4)

    new = _MARK.sub(sub, text)
    missing = set(renderers) - seen
    if missing:
        raise SystemExit(f"{DOC}: no generated section(s) {sorted(missing)}")
    return new


def main(argv: list[str]) -> int:
    text = DOC.read_text(encoding="utf-8")
    new = render(text)
    if "--check" in argv:
        if new != text:
            print(f"{DOC} is stale: run python docs/gen_state_diagrams.py", file=sys.stderr)
            return 1
        return 0
    if new != text:
        DOC.write_text(new, encoding="utf-8")
        print(f"updated {DOC}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))

"""Calibration sessions over a :class:`~marmctl.client.MarmClient`: dump, diff, load,
rollback.

Theory of operation
-------------------
Everything goes through the server's SDO commands (several objects per request):

* :func:`dump` reads every readable entry of each node's EDS (``sdo_read_many`` in
  chunks; a chunk that aborts is read again object by object, so one unreadable object
  costs only itself) and returns the values; :func:`marmctl.calibration.dcf.write_dcf`
  turns them into DCF files.
* :func:`diff` reads the live value of every entry a DCF has a ``ParameterValue`` for and
  returns the :class:`Difference` list, each with the action a load would take (a value
  the load would refuse says ``refused: why``, :func:`loadable_value`).
* :func:`load` is two-phase. **Plan** (nothing written): read each DCF with the node's
  EDS types, refuse a file for another device class, check every value against the EDS
  (type, limits, finite), read the live values, keep the writable entries that differ.
  Which entries a load writes (:func:`load_action`): writable, not process data
  (PDO-mappable: the server drives those every cycle), not a communication object
  (0x1000-0x1FFF: SYNC/EMCY COB-ids, the cycle period, heartbeats, PDO configuration,
  the store/restore commands themselves: the master owns them), and — unless
  ``include_volatile`` — a stored parameter (``ParameterStore=1``: what 0x1010 keeps;
  the other writable objects are run-time settings or commands such as ``tare_command``,
  which a file should not replay). Objects not in the node's EDS are skipped with a
  warning. **Execute**: create the journal (header fsynced), then for each change an
  ``intent`` record (fsynced) *before* the SDO write, the write, a read-back, a
  ``result`` record; then, with ``store``, ``0x1010:1 = 0x65766173`` ("save") per node;
  an ``end`` record. Any failure or Ctrl-C stops the load at once (the end record says
  ``failed``/``interrupted``) and the exception propagates: the journal names every value
  that may have changed.
* :func:`rollback` restores the ``old`` value of every intent of a journal, newest first,
  each verified by read-back; a value that already has its old value is left alone, so a
  rollback can be repeated (after a crash of the rollback itself, too). Nodes the load
  stored are stored again, so the persisted parameters go back as well.

SDO writes are allowed only while the motors are off (client states CONNECTED,
SLAVES_DESCRIBED, MOTORS_STOPPED); load and rollback check that before writing anything.

On a busy bus (:class:`SdoCalls`): a request's reply timeout grows with its number of
objects; an SDO timeout is retried after a growing pause (a late response left behind
by a timed-out transfer must not be taken for the next answer), a read after any abort.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from marmctl.calibration.errors import CalibrationError, JournalError, ValuesRefused, VerifyError
from marmctl.calibration.journal import JournalWriter, journal_name, read_journal, utc_now
from marmctl.client import MarmClient
from marmctl.config import RobotConfig, load_robot_config
from marmctl.control.sdo import NO_RETRY, PATIENT_READ, PATIENT_WRITE, read_each, with_retry
from marmctl.errors import (
    CommandRejected,
    IllegalTransition,
    SdoAbortError,
    SdoValidationError,
)
from marmctl.od.dcf import (
    Dcf,
    Key,
    check_identity,
    read_dcf,
    values_equal,
)
from marmctl.od.dictionary import EdsDictionary, ObjectEntry, load_eds
from marmctl.od.values import to_python
from marmctl.protocol.messages import SdoKey, SdoResult, SdoValue
from marmctl.protocol.states import CLIENT_TABLE, ClientEvent, allowed_states, is_allowed

__all__ = [
    "DEFAULT_JOURNAL_DIR",
    "SAVE_SIGNATURE",
    "Change",
    "Difference",
    "LoadReport",
    "LoadedFile",
    "NodeDump",
    "Restore",
    "RollbackReport",
    "dictionaries_for",
    "diff",
    "dump",
    "load",
    "load_action",
    "loadable_value",
    "rollback",
]

#: Where :func:`load` keeps its journals unless told otherwise.
DEFAULT_JOURNAL_DIR = Path("calibration-journals")
#: ``"save"`` written to 0x1010:1 stores the parameters (CiA 301).
SAVE_SIGNATURE = 0x65766173
_STORE_ADDRESS = "0x1010:1"
#: objects per SDO_READ request (the protocol allows 64; 8 keeps a request well within
#: the client's reply timeout on a slow bus)
READ_CHUNK = 8
#: attempts of a store (0x1010:1) that timed out: a device answers a store only once its
#: non-volatile memory is written, which can take longer than the master's SDO timeout
_STORE_ATTEMPTS = 5
#: reply time allowed per object of a request, on top of the client's reply timeout
_PER_OBJECT_S = 0.6

ProgressNode = Callable[[int, int, int], None]


def dictionaries_for(config: RobotConfig | None = None) -> dict[int, EdsDictionary]:
    """``{node id: EdsDictionary}`` of every node of a robot configuration.

    :param config: the configuration (default: :func:`marmctl.config.load_robot_config`).
    :raises ConfigError: the default configuration cannot be read.
    :raises OSError: an EDS file cannot be read.
    :raises ValueError: an EDS file has an unsupported data type.
    """
    cfg = config if config is not None else load_robot_config()
    return {n.node_id: load_eds(n.eds_path) for n in cfg.nodes}


def dictionary_of(dictionaries: Mapping[int, EdsDictionary], node: int) -> EdsDictionary:
    try:
        return dictionaries[node]
    except KeyError:
        known = ", ".join(map(str, sorted(dictionaries)))
        raise CalibrationError(f"node {node} is not in the robot configuration "
                               f"(nodes: {known})") from None


def _check_can_write(client: MarmClient) -> None:
    """Refuse before anything is written when the client state forbids SDO writes."""
    state = client.state
    if not is_allowed(CLIENT_TABLE, state, ClientEvent.SDO_WRITE):
        raise IllegalTransition(state, ClientEvent.SDO_WRITE,
                                allowed_states(CLIENT_TABLE, ClientEvent.SDO_WRITE))


# --- reading values -----------------------------------------------------------------


class SdoCalls:
    """The SDO calls of a session: per-request reply timeouts scaled by the number of
    objects (the server answers a request once every object is done, and each object
    can take up to the master's SDO timeout), and the retry policy of
    :mod:`marmctl.control.sdo`."""

    def __init__(self, client: MarmClient, reply_timeout_s: float) -> None:
        self.client = client
        self.base_s = reply_timeout_s

    def timeout(self, objects: int) -> float:
        """The reply timeout of a request of ``objects`` objects (per attempt)."""
        return self.base_s + _PER_OBJECT_S * objects

    def read_many(self, node: int, entries: Sequence[ObjectEntry]
                  ) -> tuple[SdoResult, ...]:
        """One SDO_READ of several entries (no retry)."""
        return self.client.sdo_read_many([SdoKey(node, e.address) for e in entries],
                                         timeout_s=self.timeout(len(entries)))

    def read(self, node: int, address: str) -> SdoValue:
        """Read one object (retried: :data:`~marmctl.control.sdo.PATIENT_READ`)."""
        return with_retry(lambda: self.client.read_sdo(node, address,
                                                       timeout_s=self.timeout(1)),
                          PATIENT_READ)

    def write(self, node: int, address: str, value: SdoValue,
              attempts: int = PATIENT_WRITE.attempts) -> None:
        """Write one object (retried after a timeout only:
        :data:`~marmctl.control.sdo.PATIENT_WRITE`)."""
        with_retry(lambda: self.client.write_sdo(node, {address: value},
                                                 timeout_s=self.timeout(1)),
                   dataclasses.replace(PATIENT_WRITE, attempts=attempts))


def read_entries(sdo: SdoCalls, node: int, entries: Sequence[ObjectEntry]
                  ) -> tuple[dict[Key, SdoValue], dict[Key, str]]:
    """Read entries in requests of :data:`READ_CHUNK`; a request that fails is read
    again object by object (:func:`marmctl.control.sdo.read_each`)."""
    values: dict[Key, SdoValue] = {}
    errors: dict[Key, str] = {}
    results = read_each(sdo.client, [SdoKey(node, e.address) for e in entries],
                        chunk=READ_CHUNK, chunk_policy=NO_RETRY, policy=PATIENT_READ,
                        pause_s=PATIENT_READ.pause_s, timeout_s=sdo.timeout)
    for entry, result in zip(entries, results, strict=True):
        if isinstance(result, Exception):
            errors[(entry.index, entry.sub)] = str(result)
        elif result.value is None:
            errors[(entry.index, entry.sub)] = result.error or "no value"
        else:
            values[(entry.index, entry.sub)] = result.value
    return values, errors


@dataclass(frozen=True)
class NodeDump:
    """The values read from one node."""

    node_id: int
    values: dict[Key, SdoValue]  #: every entry read
    errors: dict[Key, str]  #: entries that could not be read, and why
    failed: str = ""  #: why the node could not be read at all ("" = it could)

    @property
    def ok(self) -> bool:
        """The node answered."""
        return not self.failed


def dump(
    client: MarmClient,
    nodes: Iterable[int],
    dictionaries: Mapping[int, EdsDictionary],
    *,
    on_node: ProgressNode | None = None,
    reply_timeout_s: float = 1.0,
) -> dict[int, NodeDump]:
    """Read every readable entry of each node's EDS.

    A node that does not answer its first read (the device type 0x1000, one object) is
    reported as failed (``NodeDump.failed``) and not read further; the others go on.

    :param on_node: called after each node with (node, nodes done, nodes in all).
    :param reply_timeout_s: the reply timeout of a one-object request (more per object).
    :raises CalibrationError: a node is not in ``dictionaries``.
    :raises CommandTimeout: the server does not answer.
    :raises NotAliveError: the server is not alive.
    """
    ids = list(dict.fromkeys(nodes))
    for node in ids:
        dictionary_of(dictionaries, node)
    sdo = SdoCalls(client, reply_timeout_s)
    out: dict[int, NodeDump] = {}
    for done, node in enumerate(ids, start=1):
        entries = [e for e in dictionaries[node] if e.readable]
        probe = next((e for e in entries if (e.index, e.sub) == (0x1000, 0)), None)
        try:
            if probe is not None:
                sdo.read(node, probe.address)
        except (SdoAbortError, CommandRejected) as exc:
            out[node] = NodeDump(node, {}, {}, failed=str(exc))
        else:
            values, errors = read_entries(sdo, node, entries)
            out[node] = NodeDump(node, values, errors)
        if on_node is not None:
            on_node(node, done, len(ids))
    return out


# --- what a load does with an entry -------------------------------------------------


def load_action(entry: ObjectEntry, include_volatile: bool = False) -> str | None:
    """Why a load would not write ``entry`` (``None``: it would, if the value differs)."""
    if not entry.writable:
        return f"{entry.access}: never written"
    if entry.pdo_mappable:
        return "process data (PDO-mappable): the server writes it every cycle"
    if 0x1000 <= entry.index <= 0x1FFF:
        return "communication object: the master configures it"
    if not entry.stored and not include_volatile:
        return "not a stored parameter (--include-volatile loads it)"
    return None


def loadable_value(entry: ObjectEntry, value: Any,
                   node_id: int | None = None) -> tuple[Any, str | None]:
    """A DCF value as :func:`load` would write it to node ``node_id`` (whose id resolves
    ``$NODEID`` in the EDS limits): ``(converted, None)``, or ``(None, why)`` when the
    load would refuse it (data type, EDS limits, NaN/inf)."""
    try:
        converted = to_python(entry, value, node_id)
    except SdoValidationError as exc:
        return None, str(exc)
    if isinstance(converted, float) and not math.isfinite(converted):
        return None, (f"{entry.describe()}: {converted!r} cannot be written (the protocol "
                      "carries no NaN/inf)")
    return converted, None


@dataclass(frozen=True)
class Difference:
    """One entry whose DCF value differs from the node's live value."""

    node: int
    index: int
    sub: int
    name: str
    data_type: str
    access: str
    file_value: Any
    live_value: Any  #: None when it could not be read (``error``) or is not in the EDS
    action: str  #: ``load``, ``skip: why``, or ``refused: why`` (load would refuse the file)
    error: str = ""

    @property
    def address(self) -> str:
        """``0x2011:2``."""
        return f"0x{self.index:04X}:{self.sub}"

    @property
    def loadable(self) -> bool:
        """A load would write this entry."""
        return self.action == "load"


def _as_dcf(dcf: Dcf | str | Path, dictionary: EdsDictionary, node: int) -> Dcf:
    if isinstance(dcf, Dcf):
        return dcf
    return read_dcf(dcf, dictionary, node_id=node)


def diff(
    client: MarmClient,
    node: int,
    dcf: Dcf | str | Path,
    *,
    dictionaries: Mapping[int, EdsDictionary] | None = None,
    include_readonly: bool = False,
    include_volatile: bool = False,
    reply_timeout_s: float = 1.0,
) -> list[Difference]:
    """What differs between a DCF and a node, in index order.

    :param dcf: a DCF path or one read with the node's EDS.
    :param dictionaries: ``{node: EDS}`` (default: from the robot configuration).
    :param include_readonly: also compare ``ro``/``const`` entries (measurements and
        identity differ all the time; by default only writable entries are compared).
    :param include_volatile: for the action column, as :func:`load` would be called.
    :param reply_timeout_s: the reply timeout of a one-object request (more per object).
    :raises CalibrationError: the node is not configured.
    :raises DcfError: the DCF cannot be read, or is for another device class.
    :raises CommandTimeout: the server does not answer.
    :raises NotAliveError: the server is not alive.
    """
    dicts = dictionaries if dictionaries is not None else dictionaries_for()
    dictionary = dictionary_of(dicts, node)
    parsed = _as_dcf(dcf, dictionary, node)
    check_identity(parsed, dictionary, node)
    out: list[Difference] = [
        Difference(node, u.index, u.sub, f"[{u.section}]", "", "", u.text, None,
                   f"skip: not in {dictionary.file_name}")
        for u in parsed.unknown]
    entries = []
    for key in sorted(parsed.values):
        entry = dictionary.get(*key)
        if entry is None or not entry.readable:
            continue
        if not include_readonly and not entry.writable:
            continue
        entries.append(entry)
    live, errors = read_entries(SdoCalls(client, reply_timeout_s), node, entries)
    for entry in entries:
        key = (entry.index, entry.sub)
        reason = load_action(entry, include_volatile)
        action = "load" if reason is None else f"skip: {reason}"
        if reason is None:
            refusal = loadable_value(entry, parsed.values[key], node)[1]
            if refusal is not None:  # load refuses the whole file for it
                action = f"refused: {refusal}"
        if key in errors:
            out.append(Difference(node, entry.index, entry.sub, entry.name,
                                  entry.data_type.name, entry.access, parsed.values[key],
                                  None, action, errors[key]))
        elif not values_equal(entry, parsed.values[key], live[key]):
            out.append(Difference(node, entry.index, entry.sub, entry.name,
                                  entry.data_type.name, entry.access, parsed.values[key],
                                  live[key], action))
    return sorted(out, key=lambda d: (d.index, d.sub))


# --- load -------------------------------------------------------------------------------


@dataclass
class Change:
    """One write of a load."""

    node: int
    index: int
    sub: int
    name: str
    data_type: str
    old: Any  #: the live value before the load
    new: Any  #: the value from the DCF (converted to the data type)
    file: str
    status: str = "planned"  #: planned, verified, mismatch, failed
    read_back: Any = None
    error: str = ""

    @property
    def address(self) -> str:
        """``0x2011:2``."""
        return f"0x{self.index:04X}:{self.sub}"


@dataclass(frozen=True)
class LoadedFile:
    """One DCF of a load."""

    path: Path
    sha256: str
    node: int
    values: int  #: entries with a ParameterValue
    skipped: dict[str, int]  #: entries a load does not write, counted by reason


@dataclass
class LoadReport:
    """What a load did (or, with ``dry_run``, would do)."""

    files: list[LoadedFile] = field(default_factory=list)
    changes: list[Change] = field(default_factory=list)  #: the writes, in order
    unchanged: int = 0  #: loadable entries that already had the DCF value
    warnings: list[str] = field(default_factory=list)
    stored: list[int] = field(default_factory=list)  #: nodes stored (0x1010)
    journal: Path | None = None  #: None for a dry run
    dry_run: bool = False
    status: str = "planned"  #: completed or dry-run

    @property
    def nodes(self) -> list[int]:
        """The nodes of the files, in order."""
        return list(dict.fromkeys(f.node for f in self.files))


def _expand(paths: str | Path | Sequence[str | Path]) -> list[Path]:
    items = [paths] if isinstance(paths, (str, Path)) else list(paths)
    out: list[Path] = []
    for item in items:
        path = Path(item)
        if path.is_dir():
            found = sorted(path.glob("*.dcf"))
            if not found:
                raise CalibrationError(f"no .dcf file in {path}")
            out.extend(found)
        else:
            out.append(path)
    if not out:
        raise CalibrationError("load: name at least one DCF file")
    return out


def _plan_file(sdo: SdoCalls, path: Path, node: int | None,
               dictionaries: Mapping[int, EdsDictionary], include_volatile: bool,
               report: LoadReport) -> list[Change]:
    # the node the caller names resolves $NODEID from the first read on (CiA 306 lets a
    # DCF have no NodeID)
    first = read_dcf(path, node_id=node)
    target = node if node is not None else first.node_id
    if target is None:
        raise CalibrationError(f"{path.name} has no [DeviceComissioning] NodeID: give "
                               "--node")
    dictionary = dictionary_of(dictionaries, target)
    dcf = read_dcf(path, dictionary, node_id=target)
    if dcf.sha256 != first.sha256:
        raise CalibrationError(f"{path} changed while it was being read")
    check_identity(dcf, dictionary, target)
    report.warnings.extend(dcf.warnings)
    for u in dcf.unknown:
        report.warnings.append(f"{path.name}: [{u.section}] is not in "
                               f"{dictionary.file_name} (node {target}): skipped")
    skipped: dict[str, int] = {}
    wanted: list[tuple[ObjectEntry, Any]] = []
    problems: list[str] = []
    for key in sorted(dcf.values):
        entry = dictionary.get(*key)
        assert entry is not None  # read_dcf keeps only entries of the dictionary
        reason = load_action(entry, include_volatile)
        if reason is not None:
            skipped[reason] = skipped.get(reason, 0) + 1
            continue
        converted, refusal = loadable_value(entry, dcf.values[key], target)
        if refusal is not None:
            problems.append(f"[{dcf.sections[key]}] {refusal}")
            continue
        wanted.append((entry, converted))
    if problems:
        raise ValuesRefused(f"{path.name}: {len(problems)} value(s) refused, nothing "
                            "was written:\n  " + "\n  ".join(problems))
    report.files.append(LoadedFile(path, dcf.sha256, target, len(dcf.values), skipped))
    live, errors = read_entries(sdo, target, [e for e, _ in wanted])
    if errors:
        listed = "; ".join(f"0x{i:04X}:{s}: {why}" for (i, s), why in sorted(errors.items()))
        raise CalibrationError(f"node {target}: cannot read the current value of "
                               f"{len(errors)} object(s), nothing was written: {listed}")
    changes = []
    for entry, value in wanted:
        old = live[(entry.index, entry.sub)]
        if values_equal(entry, old, value):
            report.unchanged += 1
            continue
        changes.append(Change(target, entry.index, entry.sub, entry.name,
                              entry.data_type.name, old, value, str(path)))
    return changes


def load(
    client: MarmClient,
    dcf_path: str | Path | Sequence[str | Path],
    node: int | None = None,
    dry_run: bool = False,
    store: bool = False,
    journal_dir: str | Path = DEFAULT_JOURNAL_DIR,
    *,
    dictionaries: Mapping[int, EdsDictionary] | None = None,
    include_volatile: bool = False,
    on_journal: Callable[[Path], None] | None = None,
    on_change: Callable[[Change], None] | None = None,
    reply_timeout_s: float = 1.0,
) -> LoadReport:
    """Write the values of one or more DCFs that differ from the nodes' values.

    :param dcf_path: a DCF, several, or a directory of ``*.dcf``.
    :param node: the target node (default: each file's NodeID; only with one file).
    :param dry_run: plan only: nothing is written, no journal.
    :param store: store (0x1010:1 = "save") each node afterwards, even when nothing
        differed.
    :param journal_dir: where the journal goes (created if missing).
    :param dictionaries: ``{node: EDS}`` (default: from the robot configuration).
    :param include_volatile: also write writable entries that are not stored parameters.
    :param on_journal: called with the journal's path once it exists (before any write).
    :param on_change: called after each change (verified); may raise to stop the load.
    :param reply_timeout_s: the reply timeout of a one-object request (more per object).
    :raises CalibrationError: bad input, nothing written: no file, ``node`` with several
        files, a node not configured, a value refused by the EDS, a current value
        unreadable.
    :raises IllegalTransition: the motors are on (SDO writes are refused), nothing
        written.
    :raises DcfError: a DCF cannot be read, or is for another device class.
    :raises JournalError: the journal cannot be written (no SDO write without its intent).
    :raises VerifyError: a value read back differs (the load stops; see the journal).
    :raises SdoAbortError: a device refused a write (the load stops; see the journal).
    :raises CommandTimeout: the server stopped answering (the load stops).
    :raises KeyboardInterrupt: Ctrl-C (the load stops; the journal says "interrupted").
    """
    paths = _expand(dcf_path)
    if node is not None and len(paths) > 1:
        raise CalibrationError("--node applies to one DCF only")
    dicts = dictionaries if dictionaries is not None else dictionaries_for()
    if not dry_run:
        _check_can_write(client)
    report = LoadReport(dry_run=dry_run)
    sdo = SdoCalls(client, reply_timeout_s)
    changes: list[Change] = []
    for path in paths:
        changes.extend(_plan_file(sdo, path, node, dicts, include_volatile, report))
    report.changes = changes
    if dry_run:
        report.status = "dry-run"
        return report

    nodes = report.nodes
    header = {"files": [{"path": str(f.path.resolve()), "sha256": f.sha256, "node": f.node}
                        for f in report.files],
              "nodes": nodes, "store": store, "include_volatile": include_volatile,
              "planned": len(changes)}
    with JournalWriter.create(journal_dir, header, journal_name(nodes)) as journal:
        report.journal = journal.path
        if on_journal is not None:
            on_journal(journal.path)
        done = 0
        try:
            for change in changes:
                _apply(sdo, journal, dicts[change.node], change)
                done += 1
                if on_change is not None:
                    on_change(change)
            if store:
                for target in nodes:
                    _store(sdo, journal, target, dicts[target], report)
        except BaseException as exc:
            status = "interrupted" if isinstance(exc, KeyboardInterrupt) else "failed"
            with contextlib.suppress(JournalError):  # usable without its end record
                journal.end(status, done=done, planned=len(changes),
                            error=f"{type(exc).__name__}: {exc}")
            exc.add_note(f"calibration journal: {journal.path} (undo with: marmctl sdo "
                         f"rollback {journal.path})")
            raise
        journal.end("completed", done=done, planned=len(changes), stored=report.stored)
    report.status = "completed"
    return report


def _apply(sdo: SdoCalls, journal: JournalWriter, dictionary: EdsDictionary,
           change: Change) -> None:
    entry = dictionary.get(change.index, change.sub)
    assert entry is not None
    seq = journal.intent(node=change.node, index=change.index, sub=change.sub,
                         name=change.name, data_type=change.data_type, old=change.old,
                         new=change.new, file=change.file)
    try:
        sdo.write(change.node, entry.address, change.new)
        read_back = sdo.read(change.node, entry.address)
    except BaseException as exc:
        change.status, change.error = "failed", str(exc)
        journal.result(seq, "failed", error=f"{type(exc).__name__}: {exc}")
        raise
    change.read_back = read_back
    if not values_equal(entry, read_back, change.new):
        change.status = "mismatch"
        journal.result(seq, "mismatch", read_back=read_back)
        raise VerifyError(change.node, entry.address, change.new, read_back)
    change.status = "verified"
    journal.result(seq, "verified", read_back=read_back)


def _store(sdo: SdoCalls, journal: JournalWriter, node: int,
           dictionary: EdsDictionary, report: LoadReport) -> None:
    if dictionary.get(0x1010, 1) is None:
        report.warnings.append(f"node {node}: {dictionary.file_name} has no 0x1010:1; "
                               "not stored")
        return
    journal.store(node)
    try:
        sdo.write(node, _STORE_ADDRESS, SAVE_SIGNATURE, _STORE_ATTEMPTS)
    except BaseException as exc:
        journal.store_result(node, "failed", f"{type(exc).__name__}: {exc}")
        raise
    journal.store_result(node, "stored")
    report.stored.append(node)


# --- rollback ---------------------------------------------------------------------------


@dataclass
class Restore:
    """One value a rollback put back (or found already back)."""

    node: int
    index: int
    sub: int
    name: str
    target: Any  #: the journal's old value
    data_type: str = ""  #: the journal's data type name (REAL32, ...)
    before: Any = None  #: the value found before restoring
    status: str = "planned"  #: planned, restored, already, mismatch, failed
    read_back: Any = None
    error: str = ""

    @property
    def address(self) -> str:
        """``0x2011:2``."""
        return f"0x{self.index:04X}:{self.sub}"


@dataclass
class RollbackReport:
    """What a rollback did (or, with ``dry_run``, would do)."""

    journal: Path
    restores: list[Restore] = field(default_factory=list)  #: newest intent first
    stored: list[int] = field(default_factory=list)  #: nodes stored again (0x1010)
    store_errors: dict[int, str] = field(default_factory=dict)  #: nodes whose store failed
    warnings: list[str] = field(default_factory=list)
    dry_run: bool = False
    load_finished: bool = True  #: the journal's load wrote its end record

    @property
    def failed(self) -> list[Restore]:
        """The values that could not be restored."""
        return [r for r in self.restores if r.status in ("failed", "mismatch")]

    @property
    def ok(self) -> bool:
        """Every value is back (and every store asked for succeeded)."""
        return not self.failed and not self.store_errors


def rollback(
    client: MarmClient,
    journal_path: str | Path,
    *,
    dry_run: bool = False,
    store: bool | None = None,
    dictionaries: Mapping[int, EdsDictionary] | None = None,
    on_restore: Callable[[Restore], None] | None = None,
    reply_timeout_s: float = 1.0,
) -> RollbackReport:
    """Restore the old value of every intent of a journal, newest first, verified.

    Idempotent: a value that already has its old value is not written again. A value
    that cannot be restored (abort, mismatch) is reported and the others go on.

    :param dry_run: only read and report what would be restored.
    :param store: store the nodes afterwards; ``None``: those the load stored (or tried
        to), so the persisted parameters go back too.
    :param dictionaries: ``{node: EDS}`` (default: from the robot configuration).
    :param on_restore: called after each value.
    :param reply_timeout_s: the reply timeout of a one-object request (more per object).
    :raises JournalError: not a journal, or damaged before its last line; it cannot be
        appended to.
    :raises IllegalTransition: the motors are on (SDO writes are refused).
    :raises CommandTimeout: the server stopped answering (run the rollback again).
    :raises KeyboardInterrupt: Ctrl-C (run the rollback again).
    """
    path = Path(journal_path)
    journal = read_journal(path)
    report = RollbackReport(path, dry_run=dry_run, load_finished=journal.finished)
    if journal.torn_tail:
        report.warnings.append("the journal's last line was torn (a crash while writing "
                               "it) and was ignored")
    intents = journal.to_undo()
    if not intents:
        report.warnings.append("nothing to restore: the journal has no write")
        return report
    dicts = dictionaries if dictionaries is not None else dictionaries_for()
    if not dry_run:
        _check_can_write(client)
    sdo = SdoCalls(client, reply_timeout_s)
    touched = list(dict.fromkeys(i.node for i in journal.intents))
    if store is None:
        store_nodes = [n for n in dict.fromkeys(journal.stores) if n in touched]
    else:
        store_nodes = touched if store else []
    writer = None if dry_run else JournalWriter.append_to(path)
    try:
        if writer is not None:
            writer.write({"type": "rollback_begin", "intents": len(intents),
                          "time": utc_now()})
        for intent in intents:
            item = Restore(intent.node, intent.index, intent.sub, intent.name, intent.old,
                           intent.data_type)
            report.restores.append(item)
            _restore(sdo, dicts, item, dry_run)
            if writer is not None:
                writer.write({"type": "restore", "seq": intent.seq, "node": item.node,
                              "index": item.index, "sub": item.sub, "status": item.status,
                              "error": item.error, "time": utc_now()})
            if on_restore is not None:
                on_restore(item)
        if not dry_run:
            for node in store_nodes:
                try:
                    sdo.write(node, _STORE_ADDRESS, SAVE_SIGNATURE, _STORE_ATTEMPTS)
                except (SdoAbortError, CommandRejected) as exc:
                    report.store_errors[node] = str(exc)
                    continue
                report.stored.append(node)
        if writer is not None:
            writer.write({"type": "rollback_end", "status": "completed" if report.ok
                          else "incomplete", "failed": len(report.failed),
                          "stored": report.stored, "time": utc_now()})
    except BaseException as exc:
        if writer is not None:
            with contextlib.suppress(JournalError):
                writer.write({"type": "rollback_end", "status": "interrupted",
                              "error": f"{type(exc).__name__}: {exc}", "time": utc_now()})
        raise
    finally:
        if writer is not None:
            writer.close()
    return report


def _restore(sdo: SdoCalls, dicts: Mapping[int, EdsDictionary], item: Restore,
             dry_run: bool) -> None:
    dictionary = dicts.get(item.node)
    entry = dictionary.get(item.index, item.sub) if dictionary is not None else None
    if entry is None:
        item.status = "failed"
        item.error = (f"0x{item.index:04X}:{item.sub} of node {item.node} is not in the "
                      "configuration's EDS")
        return
    try:
        item.before = sdo.read(item.node, entry.address)
        if values_equal(entry, item.before, item.target):
            item.status = "already"
            return
        if dry_run:
            item.status = "planned"
            return
        sdo.write(item.node, entry.address, item.target)
        item.read_back = sdo.read(item.node, entry.address)
    except (SdoAbortError, CommandRejected) as exc:
        item.status, item.error = "failed", str(exc)
        return
    item.status = "restored" if values_equal(entry, item.read_back, item.target) \
        else "mismatch"


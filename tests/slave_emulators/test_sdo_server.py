"""SDO server: sans-IO protocol checks, then an independent canopen master over the emulator.

The master side is canopen's ``Network`` + ``RemoteNode`` (not our code), plus raw frames
where canopen cannot produce the bad request (toggle error, block transfer, timeout).
"""

from __future__ import annotations

import gc
import struct
import time
from collections.abc import Iterator
from pathlib import Path

import canopen
import pytest
from emulatorkit import DRIVE_EDS, RawMaster, abort_code, canopen_network, running_emulator

from slave_emulators.emulated_robot import EmulatedRobot
from slave_emulators.od_store import AbortCode, ObjectInfo, ObjectStore, Value
from slave_emulators.sdo_server import SdoServer

pytestmark = pytest.mark.timeout(60)

NODE = 12

_WO_EDS = """
[DeviceInfo]
VendorName=test
ProductName=write only test

[1000]
ParameterName=Device type
ObjectType=0x7
DataType=0x0007
AccessType=ro
DefaultValue=0x1
PDOMapping=0

[2100]
ParameterName=secret
ObjectType=0x7
DataType=0x0007
AccessType=wo
DefaultValue=0x0
PDOMapping=0
"""


# ---------------------------------------------------------------------------- sans-IO
def _server(store: ObjectStore, timeout_s: float = 1.0) -> SdoServer:
    def commit(info: ObjectInfo, value: Value) -> None:
        store.values[info.key] = value

    return SdoServer(store, commit, timeout_s=timeout_s)


def _initiate_upload(index: int, sub: int) -> bytes:
    return struct.pack("<BHB4x", 0x40, index, sub)


def test_expedited_and_segmented_upload_sans_io() -> None:
    store = ObjectStore.from_eds(DRIVE_EDS, NODE)
    server = _server(store)
    response = server.handle(_initiate_upload(0x1000, 0), 0.0)
    assert response == struct.pack("<BHBI", 0x43, 0x1000, 0, 0x00020192)
    response = server.handle(_initiate_upload(0x1008, 0), 0.0)
    assert response is not None and response[0] == 0x41
    size = struct.unpack_from("<I", response, 4)[0]
    assert size == len("MARM joint drive")
    data, toggle = b"", 0
    while True:
        segment = server.handle(bytes((0x60 | toggle << 4,)) + bytes(7), 0.0)
        assert segment is not None and segment[0] & 0x10 == toggle << 4
        data += segment[1 : 8 - ((segment[0] >> 1) & 7)]
        toggle ^= 1
        if segment[0] & 1:
            break
    assert data == b"MARM joint drive"
    assert not server.busy


def test_read_of_write_only_sans_io(tmp_path: Path) -> None:
    eds = tmp_path / "wo.eds"
    eds.write_text(_WO_EDS)
    store = ObjectStore.from_eds(eds, 5)
    server = _server(store)
    assert abort_code(server.handle(_initiate_upload(0x2100, 0), 0.0)) == 0x06010001
    download = struct.pack("<BHBI", 0x23, 0x2100, 0, 42)
    assert server.handle(download, 0.0) == struct.pack("<BHB4x", 0x60, 0x2100, 0)
    assert store.values[(0x2100, 0)] == 42


def test_segments_not_matching_the_announced_size_sans_io() -> None:
    store = ObjectStore.from_eds(DRIVE_EDS, NODE)
    server = _server(store)
    initiate = struct.pack("<BHBI", 0x21, 0x2030, 12, 10)  # 10 bytes announced
    assert server.handle(initiate, 0.0) == struct.pack("<BHB4x", 0x60, 0x2030, 12)
    last = bytes((0x01 | (4 << 1),)) + b"abc" + bytes(4)  # 3 bytes, last segment
    assert abort_code(server.handle(last, 0.0)) == AbortCode.TYPE_LENGTH_MISMATCH
    assert store.values[(0x2030, 12)] == ""


def test_transfer_timeout_and_mute_sans_io() -> None:
    store = ObjectStore.from_eds(DRIVE_EDS, NODE)
    server = _server(store, timeout_s=0.5)
    assert server.handle(_initiate_upload(0x1008, 0), 10.0) is not None
    assert server.expire(10.2) is None
    assert abort_code(server.expire(10.6)) == AbortCode.SDO_PROTOCOL_TIMED_OUT
    assert not server.busy
    server.mute(0x1018, 2)
    assert server.handle(_initiate_upload(0x1018, 2), 11.0) is None
    assert server.handle(_initiate_upload(0x1018, 1), 11.0) is not None
    server.unmute_all()
    assert server.handle(_initiate_upload(0x1018, 2), 11.0) is not None


# ---------------------------------------------------------------------------- canopen master
@pytest.fixture
def emulator_and_node() -> Iterator[tuple[EmulatedRobot, canopen.RemoteNode, RawMaster]]:
    with (
        running_emulator(sdo_timeout_s=0.3) as (emulator, raw, channel),
        canopen_network(channel) as network,
    ):
        node = canopen.RemoteNode(NODE, str(DRIVE_EDS))
        network.add_node(node)
        yield emulator, node, raw


def test_identity_and_device_name(
        emulator_and_node: tuple[EmulatedRobot, canopen.RemoteNode, RawMaster]):
    _, node, _ = emulator_and_node
    assert node.sdo[0x1018][1].raw == 0x4D41524D
    assert node.sdo[0x1018][2].raw == 0x00010402
    assert node.sdo[0x1018][3].raw == 0x00010000
    assert node.sdo[0x1018][4].raw == 0x4D000000 + NODE
    assert node.sdo[0x1000].raw == 0x00020192
    assert node.sdo.upload(0x1008, 0) == b"MARM joint drive"  # 16 bytes: segmented
    assert node.sdo[0x100A].raw == "marm-fw 1.0.0"


def test_segmented_download_of_a_string(
    emulator_and_node: tuple[EmulatedRobot, canopen.RemoteNode, RawMaster],
) -> None:
    emulator, node, _ = emulator_and_node
    text = "the quick brown fox jumps over the lazy dog"
    node.sdo.download(0x2030, 12, text.encode())
    assert node.sdo.upload(0x2030, 12) == text.encode()
    assert emulator.nodes[NODE].store.get((0x2030, 12)) == text
    node.sdo.download(0x2030, 12, b"")
    assert node.sdo.upload(0x2030, 12) == b""
    node.sdo.download(0x2030, 13, bytes(range(20)))
    assert node.sdo.upload(0x2030, 13) == bytes(range(20))
    node.sdo[0x2030][11].raw = 3.25
    assert node.sdo[0x2030][11].raw == 3.25
    node.sdo[0x2030][5].raw = -(2**40)
    assert node.sdo[0x2030][5].raw == -(2**40)


def _abort(call: object, *args: object) -> int:
    with pytest.raises(canopen.SdoAbortedError) as info:
        call(*args)  # type: ignore[operator]
    code = int(info.value.code)
    # canopen leaves the stream of an aborted download open (the traceback holds it); its
    # finalizer sends SDO traffic from inside whatever runs when the garbage collector
    # does. Inside canopen's next send_message that waits for the network's send lock it
    # already holds, 2 s per stream (seen: 60 s for this test). Finalize it here, where no
    # lock is held.
    del info
    gc.collect()
    return code


def test_abort_codes(
        emulator_and_node: tuple[EmulatedRobot, canopen.RemoteNode, RawMaster]) -> None:
    emulator, node, _ = emulator_and_node
    sdo = node.sdo
    u32 = struct.pack("<I", 1)
    assert _abort(sdo.upload, 0x1234, 0) == 0x06020000
    assert _abort(sdo.download, 0x1234, 0, u32) == 0x06020000
    assert _abort(sdo.upload, 0x1000, 1) == 0x06090011  # subindex on a plain VAR
    assert _abort(sdo.upload, 0x2011, 9) == 0x06090011
    assert _abort(sdo.download, 0x1000, 0, u32) == 0x06010002
    # read-only checked at INITIATE: a segmented download is refused before any segment
    assert _abort(sdo.download, 0x1008, 0, b"a much longer name") == 0x06010002
    assert _abort(sdo.download, 0x1017, 0, b"\x01\x02\x03\x04") == 0x06070012
    assert _abort(sdo.download, 0x1014, 0, b"\x01\x02") == 0x06070013
    assert _abort(sdo.download, 0x1014, 0, bytes(8)) == 0x06070012  # segmented, at initiate
    assert _abort(sdo.download, 0x2000, 0, b"\x50") == 0x06090030  # not one of the six
    assert _abort(sdo.download, 0x6060, 0, b"\x05") == 0x06090030  # mode 5 unsupported
    assert _abort(sdo.download, 0x2002, 1, struct.pack("<f", float("nan"))) == 0x06090030
    assert _abort(sdo.download, 0x2011, 2, struct.pack("<f", 2.5)) == 0x06090031
    assert _abort(sdo.download, 0x2011, 2, struct.pack("<f", 0.1)) == 0x06090032
    assert _abort(sdo.download, 0x6060, 0, b"\x0b") == 0x06090031  # above HighLimit 10
    assert _abort(sdo.download, 0x1010, 1, u32) == 0x08000020  # wrong "save" signature
    # device state: mode and joint limits are frozen while operation is enabled
    for controlword in (0x06, 0x07, 0x0F):
        sdo[0x6040].raw = controlword
    assert sdo[0x6041].raw & 0x6F == 0x27
    assert _abort(sdo.download, 0x6060, 0, b"\x08") == 0x08000022
    assert _abort(sdo.download, 0x2010, 1, struct.pack("<f", -1.0)) == 0x08000022
    sdo.download(0x6060, 0, b"\xff")  # the same value is not a change
    sdo[0x6040].raw = 0x00
    sdo.download(0x6060, 0, b"\x08")
    assert sdo[0x6061].raw in (-1, 8)  # display follows at the next measurement
    sdo.download(0x2010, 1, struct.pack("<f", -1.0))
    assert emulator.nodes[NODE].store.get((0x2010, 1)) == -1.0
    # nothing was changed by the refused requests
    assert sdo[0x2011][2].raw == 1.0
    assert sdo[0x2000].raw == 0


def test_toggle_block_and_timeout_aborts(
    emulator_and_node: tuple[EmulatedRobot, canopen.RemoteNode, RawMaster],
) -> None:
    _, _, raw = emulator_and_node
    # toggle bit: open a segmented upload and ask for the first segment with toggle 1
    response = raw.sdo(NODE, struct.pack("<BHB", 0x40, 0x1008, 0))
    assert response is not None and response[0] == 0x41
    assert abort_code(raw.sdo(NODE, b"\x70")) == 0x05030000
    # download toggle error
    assert raw.sdo(NODE, struct.pack("<BHBI", 0x21, 0x2030, 12, 14)) is not None
    assert abort_code(raw.sdo(NODE, b"\x10abcdefg")) == 0x05030000
    # block upload and block download requests are not supported
    assert abort_code(raw.sdo(NODE, struct.pack("<BHBBB", 0xA4, 0x1008, 0, 127, 0))) == 0x05040001
    assert abort_code(raw.sdo(NODE, struct.pack("<BHBI", 0xC6, 0x2030, 12, 20))) == 0x05040001
    # segments that do not add up to the size the initiate announced
    assert raw.sdo(NODE, struct.pack("<BHBI", 0x21, 0x2030, 12, 10)) is not None
    assert abort_code(raw.sdo(NODE, bytes((0x01 | 4 << 1,)) + b"abc")) == 0x06070010
    # a segment without an open transfer
    assert abort_code(raw.sdo(NODE, b"\x60")) == 0x05040001
    # an abandoned segmented transfer is aborted by the server after its timeout (0.3 s)
    response = raw.sdo(NODE, struct.pack("<BHB", 0x40, 0x1008, 0))
    assert response is not None and response[0] == 0x41
    started = time.monotonic()
    ok = raw.wait_for(
        lambda frames: any(
            m.arbitration_id == 0x580 + NODE and abort_code(bytes(m.data)) == 0x05040000
            for m in frames
        ),
        timeout=2.0,
    )
    assert ok
    assert 0.25 < time.monotonic() - started < 1.5

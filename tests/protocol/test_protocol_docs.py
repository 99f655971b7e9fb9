"""docs/protocol.md and docs/security.md as a third party reads them: the signed example
verifies with plain hmac (no import of the project), the project's codec accepts it, and
the key-file rules of security.md are what ``load_key`` does."""

from __future__ import annotations

import hashlib
import hmac
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PROTOCOL = ROOT / "docs" / "protocol.md"


def _signed_example() -> tuple[bytes, bytes, bytes]:
    """(datagram, key, full HMAC) as printed in section 12."""
    text = PROTOCOL.read_text(encoding="utf-8")
    section = text.split("#### A signed PING", 1)[1].split("<!-- END GENERATED", 1)[0]
    blocks = re.findall(r"```\n(.*?)```", section, re.S)
    datagram, _dump, key, digest = blocks[:4]
    return (bytes.fromhex(datagram.replace("\n", " ")), bytes.fromhex(key),
            bytes.fromhex(digest))


def test_the_signed_example_verifies_with_plain_hmac() -> None:
    datagram, key, digest = _signed_example()
    assert datagram[-18:-16] == b"\xc4\x10"  # bin 8 of 16 bytes, the last element
    covered = datagram[:-18]
    assert covered[0] == 0x97  # the array header is covered too
    assert hmac.new(key, covered, hashlib.sha256).digest() == digest
    assert datagram[-16:] == digest[:16]
    for i in range(len(covered)):  # any changed byte before the tag fails it
        forged = bytearray(covered)
        forged[i] ^= 0x01
        assert hmac.new(key, bytes(forged), hashlib.sha256).digest()[:16] != datagram[-16:]


def test_the_project_accepts_the_signed_example_and_refuses_it_unsigned() -> None:
    from marmctl.errors import RemoteProtocolError
    from marmctl.protocol.auth import HmacAuthenticator
    from marmctl.protocol.codec import Codec, RejectCategory
    from marmctl.protocol.messages import MessageType

    datagram, key, _ = _signed_example()
    msg = Codec(HmacAuthenticator(key)).decode(datagram)
    assert msg.msg_type == MessageType.PING and msg.session_id == 0x1A2B3C4D
    unsigned = datagram[:-18] + b"\xc4\x00"
    with pytest.raises(RemoteProtocolError) as info:
        Codec(HmacAuthenticator(key)).decode(unsigned)
    assert info.value.category == RejectCategory.UNSIGNED
    with pytest.raises(RemoteProtocolError) as info:
        Codec(HmacAuthenticator(key)).decode(datagram[:-1] + bytes([datagram[-1] ^ 1]))
    assert info.value.category == RejectCategory.BAD_AUTH


KEY = bytes(range(16, 48))


@pytest.mark.parametrize(("content", "expected"), [
    (KEY.hex().encode() + b"\n", KEY),  # hex; the editor's newline does not matter
    (b"0x" + KEY.hex().upper().encode(), KEY),  # 0x prefix, upper case
    (b"  " + " ".join(KEY.hex()[i:i + 8] for i in range(0, 64, 8)).encode() + b"\n", KEY),
    (KEY.hex()[:32].encode() + b"\n" + KEY.hex()[32:].encode() + b"\n", KEY),  # 2 lines
    (b"correct horse battery staple\n", b"correct horse battery staple\n"),  # raw: as is
    (b"correct horse battery staple", b"correct horse battery staple"),
    (b"abcdefabcdefabcdefabcdefabcdefab", bytes.fromhex("abcdefabcdefabcdefabcdefabcdefab")),
])
def test_key_files_are_read_as_security_md_says(tmp_path: Path, content: bytes,
                                                expected: bytes) -> None:
    from marmctl.protocol.auth import load_key

    path = tmp_path / "key"
    path.write_bytes(content)
    path.chmod(0o600)
    assert load_key(path, env={}) == expected
    text = (ROOT / "docs" / "security.md").read_text(encoding="utf-8")
    assert "a trailing newline is part of the key" in text  # the raw rule is documented
    assert "reads as hex" in text


def test_marm_key_is_hex_only() -> None:
    from marmctl.errors import ConfigError
    from marmctl.protocol.auth import load_key

    assert load_key(None, env={"MARM_KEY": "0x" + KEY.hex().upper()}) == KEY
    with pytest.raises(ConfigError, match="not valid hex"):
        load_key(None, env={"MARM_KEY": "correct horse battery stapler"})

"""Reading an EDS or DCF file as INI text the way real files are written.

Real files come with a UTF-8 byte-order mark, in Latin-1, with a key or a section twice,
with ``[1018Sub0]`` next to ``[1018sub1]`` and with empty values (``VendorNumber=``).
:func:`read_ini` reads all of them: UTF-8 (with or without BOM), else Latin-1; a duplicate
key or section is merged the way ``configparser`` does with ``strict=False`` (the last
value wins) and reported as a warning naming the line. The parser has the settings of
canopen's importer (``;`` starts an inline comment, keys keep their case).

:meth:`IniFile.canonical_text` is the same content as canopen's ``import_od`` can read
without tripping: no BOM, no duplicate, no empty key outside the value keys, no
``[Comments]`` or ``[DummyUsage]`` (canopen raises on a missing ``Lines`` or
``DummyNNNN`` key; neither holds an object).
"""

from __future__ import annotations

import configparser
import io
import re
from dataclasses import dataclass, field
from pathlib import Path

from marmctl.errors import EdsError

__all__ = ["IniFile", "object_key", "read_ini"]

INDEX_RE = re.compile(r"^[0-9A-Fa-f]{4}$")
SUB_RE = re.compile(r"^([0-9A-Fa-f]{4})[Ss][Uu][Bb]([0-9A-Fa-f]{1,2})$")
_SECTION_LINE = re.compile(r"^\[(?P<name>[^\]]+)\]")
_KEY_LINE = re.compile(r"^(?P<key>[^=:;#\s][^=:]*?)\s*[=:]")
#: keys whose empty value means something (an empty string, "no value")
_VALUE_KEYS = frozenset({"DefaultValue", "ParameterValue", "ParameterName", "LowLimit",
                         "HighLimit", "Denotation"})
_DROPPED_SECTIONS = frozenset({"comments", "dummyusage"})


def object_key(section: str) -> tuple[int, int | None] | None:
    """``"6041"`` -> (0x6041, None); ``"1018sub2"``/``"1018Sub2"`` -> (0x1018, 2); else
    ``None``."""
    if INDEX_RE.match(section):
        return int(section, 16), None
    m = SUB_RE.match(section)
    if m:
        return int(m.group(1), 16), int(m.group(2), 16)
    return None


@dataclass
class IniFile:
    """One parsed file: the parser, where each object's section is, and the warnings."""

    path: Path
    parser: configparser.RawConfigParser
    encoding: str
    warnings: list[str] = field(default_factory=list)
    #: (index, sub or None for the object section) -> the section name as spelled
    sections: dict[tuple[int, int | None], str] = field(default_factory=dict)

    def section_of(self, index: int, sub: int | None) -> str | None:
        """The section of an object (``sub=None``) or a sub-object, as the file spells it."""
        return self.sections.get((index, sub))

    def get(self, section: str | None, key: str) -> str | None:
        """The stripped value of ``key`` in ``section``, ``None`` when absent."""
        if section is None or not self.parser.has_option(section, key):
            return None
        return self.parser.get(section, key).strip()

    def canonical_text(self) -> str:
        """The file's content as canopen's importer reads it without raising."""
        out = configparser.RawConfigParser(interpolation=None)
        out.optionxform = str  # type: ignore[assignment,method-assign]
        for section in self.parser.sections():
            if section.lower() in _DROPPED_SECTIONS:
                continue
            out.add_section(section)
            for key, value in self.parser.items(section):
                if not value.strip() and key not in _VALUE_KEYS:
                    continue
                out.set(section, key, value)
        buffer = io.StringIO()
        out.write(buffer, space_around_delimiters=False)
        return buffer.getvalue()


def _decode(data: bytes, name: str) -> tuple[str, str, list[str]]:
    if data.startswith(b"\xef\xbb\xbf"):
        return data[3:].decode("utf-8", errors="replace"), "utf-8-sig", []
    try:
        return data.decode("utf-8"), "utf-8", []
    except UnicodeDecodeError as exc:
        return data.decode("latin-1"), "latin-1", [
            f"{name}: not UTF-8 (byte 0x{data[exc.start]:02X} at offset {exc.start}): "
            "read as Latin-1"]


def _duplicates(text: str, name: str) -> list[str]:
    """Warnings for each key or section given twice (configparser keeps the last one)."""
    found: list[str] = []
    seen_sections: dict[str, int] = {}
    keys: dict[str, int] = {}
    section = ""
    for number, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if not stripped or stripped[0] in ";#":
            continue
        m = _SECTION_LINE.match(stripped)
        if m:
            section = m.group("name").strip()
            first = seen_sections.get(section)
            if first is not None:
                found.append(f"{name}:{number}: section [{section}] again (first at line "
                             f"{first}): both are merged, the later keys win")
            else:
                seen_sections[section] = number
            continue
        k = _KEY_LINE.match(stripped)
        if k and not line[:1].isspace():
            where = f"{section}\x00{k.group('key').strip()}"
            first = keys.get(where)
            if first is not None:
                found.append(f"{name}:{number}: [{section}] {k.group('key').strip()} again "
                             f"(first at line {first}): the value of line {number} is used")
            else:
                keys[where] = number
    return found


def read_ini(path: str | Path) -> IniFile:
    """Read an EDS/DCF file (see the module docstring).

    :raises OSError: the file cannot be read.
    :raises EdsError: the text is not INI at all (a line outside any section, a line
        that is neither a section, a key nor a comment); the message names the line.
    """
    source = Path(path)
    data = source.read_bytes()
    text, encoding, warnings = _decode(data, source.name)
    warnings += _duplicates(text, source.name)
    parser = configparser.RawConfigParser(inline_comment_prefixes=(";",), strict=False,
                                          interpolation=None)
    parser.optionxform = str  # type: ignore[assignment,method-assign]
    try:
        parser.read_string(text, source=source.name)
    except configparser.MissingSectionHeaderError as exc:
        raise EdsError(f"{source.name}:{exc.lineno}: not an EDS/DCF file: text before the "
                       f"first [section]: {exc.line.strip()!r}") from None
    except configparser.ParsingError as exc:
        lines = ", ".join(f"line {n}: {line.strip()!r}" for n, line in exc.errors[:3])
        raise EdsError(f"{source.name}: not an EDS/DCF file ({lines})") from None
    except configparser.Error as exc:
        raise EdsError(f"{source.name}: not an EDS/DCF file: {exc}") from None
    ini = IniFile(source, parser, encoding, warnings)
    for section in parser.sections():
        key = object_key(section)
        if key is None:
            continue
        other = ini.sections.get(key)
        if other is not None:  # [1018sub1] and [1018Sub1]: two spellings of one entry
            warnings.append(f"{source.name}: [{section}] and [{other}] are the same entry: "
                            f"[{section}] is used")
        ini.sections[key] = section
    return ini

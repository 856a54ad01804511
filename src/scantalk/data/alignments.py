"""Phone-level alignments of speech (word, ARPAbet phone, start, end in seconds).

The TSV layout (as written by forced aligners such as pocketsphinx):
``word<TAB>phone<TAB>start_s<TAB>end_s`` with a header line; silences are ``SIL``.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

from scantalk.errors import DataError


@dataclass(frozen=True)
class PhoneInterval:
    """One aligned phone: ARPAbet symbol (stress digits removed) and its times in seconds."""

    word: str
    phone: str
    start: float
    end: float


def read_phone_alignment(path: str | Path) -> list[PhoneInterval]:
    """Read a phone alignment TSV (see the module docstring)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"{p}: cannot read the phone alignment ({exc})") from None
    rows = list(csv.reader(text.splitlines(), delimiter="\t"))
    if rows and rows[0] and rows[0][0].strip().lower() == "word":
        rows = rows[1:]
    out: list[PhoneInterval] = []
    for n, row in enumerate(rows, start=2):
        if not row or not "".join(row).strip():
            continue
        if len(row) < 4:
            raise DataError(f"{p}:{n}: expected word, phone, start_s, end_s; got {row}")
        try:
            start, end = float(row[2]), float(row[3])
        except ValueError:
            raise DataError(f"{p}:{n}: start/end are not numbers: {row[2]!r}, {row[3]!r}") from None
        if not (0 <= start <= end):
            raise DataError(f"{p}:{n}: the interval [{start}, {end}] is not ordered")
        phone = "".join(c for c in row[1].strip().upper() if not c.isdigit())
        out.append(PhoneInterval(row[0].strip(), phone, start, end))
    if not out:
        raise DataError(f"{p}: the phone alignment is empty")
    return out

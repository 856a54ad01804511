"""Mesh and point-cloud files: OBJ, PLY (ascii, binary little/big endian), OFF, STL and XYZ.

Our own numpy parsers, written for two promises:

* **Vertex order and count are kept exactly as in the file.** OBJ texture coordinates and
  normals are ignored, so a vertex is never split at a UV seam (the 6172-vertex MeshTalk
  template loads with 6172 vertices, not 6210). PLY vertex properties other than x, y, z
  (normals, colours, confidence...) are ignored.
* **Polygons are triangulated as fans** ``(v0, v1, v2), (v0, v2, v3), ...`` in file order;
  no vertex is reordered or added.

STL stores every triangle with its own three corners, so it has no shared vertices: the
reader merges *exactly* coincident corners (bit-identical coordinates) into one vertex, in
order of first appearance. Nothing is merged within a tolerance; that is the job of
:func:`scantalk.geometry.repair.repair_mesh`.

Every problem with a file raises :class:`~scantalk.errors.MeshError` naming the file and the
problem (missing, a directory, empty, unknown extension, truncated, garbage, NaN/inf
coordinates, face indices out of range, fewer than three vertices). A single triangle is
readable (it is flagged as too small by ``scantalk inspect``).

Coordinates are returned in the file's own units as float64; faces as int64, 0-based.
"""

from __future__ import annotations

import os
import re
import struct
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from scantalk.atomic import atomic_write_bytes
from scantalk.errors import MeshError
from scantalk.geometry.mesh import Mesh

__all__ = ["read_mesh", "write_mesh", "SUPPORTED_EXTENSIONS", "MIN_VERTICES"]

#: file extensions read and written by this module (lower case, with the dot)
SUPPORTED_EXTENSIONS: tuple[str, ...] = (".obj", ".ply", ".off", ".stl", ".xyz")

#: the fewest vertices a readable file may hold (one triangle, or a 3-point cloud)
MIN_VERTICES = 3

#: the largest coordinate magnitude accepted (kilometres in micrometres is 1e9; beyond 1e15
#: squared distances lose all precision and overflow follows)
MAX_COORDINATE = 1e15

_PLY_TYPES: dict[str, str] = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


# ----------------------------------------------------------------------------- helpers


def _fail(path: Path, problem: str) -> MeshError:
    return MeshError(f"{path}: {problem}")


def _fan_triangulate(flat: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Triangles (T, 3) of polygons stored back to back in ``flat`` with sizes ``counts``.

    Polygon ``(v0, ..., v(n-1))`` becomes ``(v0, vi, vi+1)`` for ``i = 1 .. n-2``.
    """
    counts = counts.astype(np.int64)
    if counts.size == 0:
        return np.zeros((0, 3), dtype=np.int64)
    if np.all(counts == 3):
        return flat.reshape(-1, 3).astype(np.int64, copy=False)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    ntri = counts - 2
    poly = np.repeat(np.arange(counts.size), ntri)
    tri_start = np.concatenate([[0], np.cumsum(ntri)[:-1]])
    local = np.arange(int(ntri.sum())) - np.repeat(tri_start, ntri) + 1
    s = starts[poly]
    return np.stack([flat[s], flat[s + local], flat[s + local + 1]], axis=1).astype(np.int64)


def _parse_floats(path: Path, text: str, what: str) -> np.ndarray:
    """All whitespace-separated numbers of ``text`` as float64, or a MeshError."""
    if not text.strip():
        return np.zeros(0, dtype=np.float64)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            arr = np.fromstring(text, dtype=np.float64, sep=" ")
    except (ValueError, DeprecationWarning) as exc:
        bad = _first_bad_token(text, float)
        raise _fail(path, f"cannot parse {what}: bad number {bad!r}") from exc
    return arr


def _first_bad_token(text: str, conv: Callable[[str], object]) -> str:
    for tok in text.split():
        try:
            conv(tok)
        except ValueError:
            return tok[:40]
    return "<unknown>"


def _rows_first3(path: Path, lines: list[str], what: str) -> np.ndarray:
    """(N, 3) float64 from lines holding at least 3 numbers each (extra columns ignored)."""
    if not lines:
        return np.zeros((0, 3), dtype=np.float64)
    n = len(lines)
    arr = _parse_floats(path, "\n".join(lines), what)
    if arr.size % n == 0 and arr.size // n >= 3:
        cols = arr.size // n
        # Fast path: every line has the same number of columns (extra columns are dropped).
        if _uniform_columns(lines, cols):
            return np.ascontiguousarray(arr.reshape(n, cols)[:, :3])
    rows = []
    for i, line in enumerate(lines):
        toks = line.split()
        if len(toks) < 3:
            raise _fail(path, f"{what} {i + 1} has {len(toks)} coordinates, expected 3: {line.strip()[:60]!r}")
        rows.append(toks[:3])
    try:
        return np.array(rows, dtype=np.float64)
    except ValueError as exc:
        raise _fail(path, f"cannot parse {what}: {exc}") from exc


def _uniform_columns(lines: list[str], cols: int) -> bool:
    return all(len(line.split()) == cols for line in lines)


def _read_bytes(path: Path) -> bytes:
    if not path.exists():
        raise _fail(path, "no such file")
    if path.is_dir():
        raise _fail(path, "is a directory, not a mesh file")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise _fail(path, f"cannot read file: {exc.strerror or exc}") from exc
    if len(data) == 0:
        raise _fail(path, "file is empty")
    return data


def _decode_text(path: Path, data: bytes, fmt: str) -> str:
    if b"\x00" in data:
        raise _fail(path, f"contains binary data (NUL bytes); not a text {fmt} file")
    return data.decode("latin-1")


def _finish(path: Path, vertices: np.ndarray, faces: np.ndarray | None) -> Mesh:
    """Validate vertex count, finiteness and index range; build the Mesh."""
    vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    nv = vertices.shape[0]
    if nv == 0:
        raise _fail(path, "no vertices in the file")
    if nv < MIN_VERTICES:
        raise _fail(path, f"only {nv} {'vertex' if nv == 1 else 'vertices'}; at least {MIN_VERTICES} are needed "
                          "for a surface or point cloud")
    finite = np.isfinite(vertices).all(axis=1)
    if not finite.all():
        bad = np.flatnonzero(~finite)
        raise _fail(path, f"{bad.size} vertices have NaN or infinite coordinates (first: vertex {int(bad[0])} = "
                          f"{vertices[bad[0]].tolist()})")
    biggest = float(np.abs(vertices).max())
    if biggest > MAX_COORDINATE:
        raise _fail(path, f"coordinates too large (|x| up to {biggest:.3g}, limit {MAX_COORDINATE:.0e}): "
                          "corrupt data or not a mesh in any length unit")
    if faces is not None:
        faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
        if faces.shape[0] == 0:
            faces = None
        else:
            lo, hi = int(faces.min()), int(faces.max())
            if lo < 0 or hi >= nv:
                bad = lo if lo < 0 else hi
                raise _fail(path, f"face index {bad} out of range: the file has {nv} vertices (valid 0..{nv - 1})")
    return Mesh(vertices, faces, path)


# ----------------------------------------------------------------------------- OBJ


_OBJ_SLASH = re.compile(r"/\S*")


def _read_obj(path: Path, data: bytes) -> Mesh:
    text = _decode_text(path, data, "OBJ").replace("\\\r\n", " ").replace("\\\n", " ")
    v_lines: list[str] = []
    f_lines: list[str] = []
    f_nverts: list[int] = []  # vertices defined before each face line (for negative indices)
    for line in text.splitlines():
        if line[:1] in (" ", "\t"):
            line = line.lstrip()
        if line.startswith("v ") or line.startswith("v\t"):
            v_lines.append(line[2:])
        elif line.startswith("f ") or line.startswith("f\t"):
            f_lines.append(line[2:])
            f_nverts.append(len(v_lines))
        # vt, vn, vp, o, g, s, usemtl, mtllib, l, p and comments are ignored
    if not v_lines:
        raise _fail(path, "no vertices ('v x y z' lines) in the OBJ file")
    vertices = _rows_first3(path, v_lines, "OBJ vertex")
    faces = None
    if f_lines:
        stripped = [_OBJ_SLASH.sub("", line.split("#", 1)[0]) for line in f_lines]
        counts = np.fromiter((len(s.split()) for s in stripped), dtype=np.int64, count=len(stripped))
        if counts.min() < 3:
            i = int(np.argmin(counts))
            raise _fail(path, f"face {i + 1} has {int(counts[i])} vertices, at least 3 are needed: "
                              f"{f_lines[i].strip()[:60]!r}")
        body = "\n".join(stripped)
        try:
            flat = np.array(body.split(), dtype=np.int64)
        except (ValueError, OverflowError) as exc:
            raise _fail(path, f"bad face index {_first_bad_token(body, int)!r}") from exc
        if flat.size != int(counts.sum()):  # pragma: no cover - split() is consistent with itself
            raise _fail(path, "inconsistent face lines")
        if np.any(flat == 0):
            raise _fail(path, "face index 0 found; OBJ indices are 1-based (or negative, relative)")
        neg = flat < 0
        if neg.any():
            defined = np.repeat(np.asarray(f_nverts, dtype=np.int64), counts)
            flat = np.where(neg, defined + flat, flat - 1)
        else:
            flat = flat - 1
        faces = _fan_triangulate(flat, counts)
    return _finish(path, vertices, faces)


# ----------------------------------------------------------------------------- PLY


@dataclass
class _PlyProperty:
    name: str
    dtype: str  # numpy type code without byte order
    count_dtype: str | None = None  # set for list properties


@dataclass
class _PlyElement:
    name: str
    count: int
    properties: list[_PlyProperty]


def _parse_ply_header(path: Path, data: bytes) -> tuple[str, list[_PlyElement], int]:
    if not data.startswith(b"ply"):
        raise _fail(path, "not a PLY file (does not start with 'ply')")
    end = -1
    for marker in (b"end_header\r\n", b"end_header\n", b"end_header\r"):
        end = data.find(marker)
        if end >= 0:
            body_start = end + len(marker)
            break
    if end < 0:
        raise _fail(path, "PLY header has no 'end_header' line (truncated or not a PLY file)")
    header = data[:end].decode("latin-1")
    fmt = None
    elements: list[_PlyElement] = []
    for raw in header.splitlines()[1:]:
        toks = raw.split()
        if not toks or toks[0] in ("comment", "obj_info"):
            continue
        if toks[0] == "format":
            if len(toks) < 2 or toks[1] not in ("ascii", "binary_little_endian", "binary_big_endian"):
                raise _fail(path, f"unknown PLY format line {raw.strip()!r}")
            fmt = toks[1]
        elif toks[0] == "element":
            if len(toks) != 3:
                raise _fail(path, f"bad PLY element line {raw.strip()!r}")
            try:
                count = int(toks[2])
            except ValueError:
                raise _fail(path, f"bad PLY element count in {raw.strip()!r}") from None
            if count < 0:
                raise _fail(path, f"negative PLY element count in {raw.strip()!r}")
            elements.append(_PlyElement(toks[1], count, []))
        elif toks[0] == "property":
            if not elements:
                raise _fail(path, f"PLY property before any element: {raw.strip()!r}")
            if len(toks) == 5 and toks[1] == "list":
                ct, it = _PLY_TYPES.get(toks[2]), _PLY_TYPES.get(toks[3])
                if ct is None or it is None or ct[0] == "f":
                    raise _fail(path, f"unsupported PLY list types in {raw.strip()!r}")
                elements[-1].properties.append(_PlyProperty(toks[4], it, ct))
            elif len(toks) == 3 and toks[1] in _PLY_TYPES:
                elements[-1].properties.append(_PlyProperty(toks[2], _PLY_TYPES[toks[1]]))
            else:
                raise _fail(path, f"unsupported PLY property line {raw.strip()!r}")
        else:
            raise _fail(path, f"unknown PLY header line {raw.strip()!r}")
    if fmt is None:
        raise _fail(path, "PLY header has no 'format' line")
    return fmt, elements, body_start


def _face_list_index(path: Path, el: _PlyElement) -> int:
    lists = [i for i, p in enumerate(el.properties) if p.count_dtype is not None]
    for i in lists:
        if el.properties[i].name in ("vertex_indices", "vertex_index"):
            return i
    if len(lists) == 1:
        return lists[0]
    raise _fail(path, "PLY face element has no 'vertex_indices' list property")


def _read_ply(path: Path, data: bytes) -> Mesh:
    fmt, elements, body_start = _parse_ply_header(path, data)
    names = [e.name for e in elements]
    if "vertex" not in names:
        raise _fail(path, "PLY file has no 'vertex' element")
    vel = elements[names.index("vertex")]
    pnames = [p.name for p in vel.properties]
    for axis in ("x", "y", "z"):
        if axis not in pnames:
            raise _fail(path, f"PLY vertex element has no '{axis}' property")
    for p in vel.properties:
        if p.count_dtype is not None:
            raise _fail(path, f"PLY vertex property {p.name!r} is a list; not supported")
    if fmt == "ascii":
        vertices, faces = _read_ply_ascii(path, data[body_start:], elements)
    else:
        vertices, faces = _read_ply_binary(path, data, body_start, elements, "<" if "little" in fmt else ">")
    return _finish(path, vertices, faces)


def _read_ply_binary(path: Path, data: bytes, offset: int, elements: list[_PlyElement],
                     bo: str) -> tuple[np.ndarray, np.ndarray | None]:
    vertices = None
    faces = None
    for el in elements:
        has_list = any(p.count_dtype is not None for p in el.properties)
        if not has_list:
            dt = np.dtype([(f"p{i}", bo + p.dtype) for i, p in enumerate(el.properties)])
            nbytes = dt.itemsize * el.count
            if offset + nbytes > len(data):
                raise _fail(path, f"truncated binary PLY: element '{el.name}' needs {nbytes} bytes at offset "
                                  f"{offset}, the file has {len(data) - offset}")
            arr = np.frombuffer(data, dtype=dt, count=el.count, offset=offset)
            offset += nbytes
            if el.name == "vertex":
                idx = {p.name: i for i, p in enumerate(el.properties)}
                with np.errstate(invalid="ignore", over="ignore"):
                    vertices = np.stack([arr[f"p{idx[a]}"].astype(np.float64) for a in "xyz"], axis=1)
            continue
        if el.name == "vertex":  # pragma: no cover - rejected earlier
            raise _fail(path, "PLY vertex element with a list property")
        want = _face_list_index(path, el) if el.name == "face" else -1
        polys, counts, offset = _binary_list_element(path, data, offset, el, bo, want)
        if el.name == "face" and polys is not None:
            faces = _polygons_to_faces(path, polys, counts)
    if vertices is None:  # pragma: no cover - checked by the caller
        raise _fail(path, "PLY file has no 'vertex' element")
    return vertices, faces


def _binary_list_element(path: Path, data: bytes, offset: int, el: _PlyElement, bo: str,
                         want: int) -> tuple[np.ndarray | None, np.ndarray | None, int]:
    """Read (or skip) a binary element with list properties; returns (flat, counts, new offset)."""
    if el.count == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), offset
    props = el.properties
    min_record = sum(np.dtype(p.count_dtype or p.dtype).itemsize for p in props)
    if el.count * min_record > len(data) - offset:
        raise _fail(path, f"truncated binary PLY: element '{el.name}' has {el.count} records, at least "
                          f"{el.count * min_record} bytes, the file has {len(data) - offset} left")
    # Fast path: guess that every list holds the same number of items as the first record.
    fixed: list[tuple[str, str]] = []
    pos = offset
    try:
        for i, p in enumerate(props):
            if p.count_dtype is None:
                fixed.append((f"p{i}", bo + p.dtype))
                pos += np.dtype(p.dtype).itemsize
            else:
                cdt = np.dtype(bo + p.count_dtype)
                if pos + cdt.itemsize > len(data):
                    raise IndexError
                n = int(np.frombuffer(data, dtype=cdt, count=1, offset=pos)[0])
                fixed.append((f"c{i}", bo + p.count_dtype))
                fixed.append((f"p{i}", bo + p.dtype, (n,)))  # type: ignore[arg-type]
                pos += cdt.itemsize + n * np.dtype(p.dtype).itemsize
    except IndexError:
        raise _fail(path, f"truncated binary PLY: element '{el.name}' starts past the end of the file") from None
    dt = np.dtype(fixed)  # type: ignore[arg-type]
    nbytes = dt.itemsize * el.count
    if offset + nbytes <= len(data):
        arr = np.frombuffer(data, dtype=dt, count=el.count, offset=offset)
        uniform = all(np.all(arr[f"c{i}"] == dt[f"p{i}"].shape[0])
                      for i, p in enumerate(props) if p.count_dtype is not None)
        if uniform:
            if want < 0:
                return None, None, offset + nbytes
            n = dt[f"p{want}"].shape[0]
            flat = arr[f"p{want}"].astype(np.int64).reshape(-1)
            return flat, np.full(el.count, n, dtype=np.int64), offset + nbytes
    # General path: variable-length records, walked one by one.
    return _binary_list_walk(path, data, offset, el, bo, want)


def _binary_list_walk(path: Path, data: bytes, offset: int, el: _PlyElement, bo: str,
                      want: int) -> tuple[np.ndarray | None, np.ndarray | None, int]:
    props = el.properties
    mv = memoryview(data)
    size = len(data)
    chunks: list[np.ndarray] = []
    counts = np.zeros(el.count, dtype=np.int64)
    unpackers = [struct.Struct(bo + np.dtype(p.count_dtype or p.dtype).char) for p in props]
    item_sizes = [np.dtype(p.dtype).itemsize for p in props]
    pos = offset
    for r in range(el.count):
        for i, p in enumerate(props):
            u = unpackers[i]
            if pos + u.size > size:
                raise _fail(path, f"truncated binary PLY: element '{el.name}' ends after {r} of {el.count} records")
            if p.count_dtype is None:
                pos += u.size
                continue
            n = u.unpack_from(mv, pos)[0]
            pos += u.size
            if n < 0:
                raise _fail(path, f"negative list length in PLY element '{el.name}' record {r}")
            end = pos + n * item_sizes[i]
            if end > size:
                raise _fail(path, f"truncated binary PLY: element '{el.name}' ends after {r} of {el.count} records")
            if i == want:
                chunks.append(np.frombuffer(data, dtype=bo + p.dtype, count=n, offset=pos))
                counts[r] = n
            pos = end
    if want < 0:
        return None, None, pos
    flat = np.concatenate(chunks).astype(np.int64) if chunks else np.zeros(0, np.int64)
    return flat, counts, pos


def _polygons_to_faces(path: Path, flat: np.ndarray, counts: np.ndarray) -> np.ndarray:
    keep = counts > 0  # empty polygons carry nothing
    if np.any(keep & (counts < 3)):
        i = int(np.flatnonzero(keep & (counts < 3))[0])
        raise _fail(path, f"face {i} has {int(counts[i])} vertices, at least 3 are needed")
    return _fan_triangulate(flat, counts[keep])


def _read_ply_ascii(path: Path, body: bytes, elements: list[_PlyElement]) -> tuple[np.ndarray, np.ndarray | None]:
    text = _decode_text(path, body, "ascii PLY")
    vals = _parse_floats(path, text, "ascii PLY data")
    pos = 0
    vertices = None
    faces = None
    for el in elements:
        props = el.properties
        has_list = any(p.count_dtype is not None for p in props)
        if not has_list:
            n = len(props) * el.count
            if pos + n > vals.size:
                raise _fail(path, f"truncated ascii PLY: element '{el.name}' needs {n} values, "
                                  f"{vals.size - pos} are left")
            block = vals[pos:pos + n].reshape(el.count, len(props)) if props else np.zeros((el.count, 0))
            pos += n
            if el.name == "vertex":
                idx = {p.name: i for i, p in enumerate(props)}
                vertices = block[:, [idx["x"], idx["y"], idx["z"]]].copy()
            continue
        want = _face_list_index(path, el) if el.name == "face" else -1
        flat, counts, pos = _ascii_list_element(path, vals, pos, el, want)
        if el.name == "face" and flat is not None:
            if flat.size and (np.any(flat != np.round(flat)) or np.abs(flat).max() > 2**62):
                raise _fail(path, "non-integer face index in ascii PLY")
            faces = _polygons_to_faces(path, flat.astype(np.int64), counts)
    if vertices is None:  # pragma: no cover - checked by the caller
        raise _fail(path, "PLY file has no 'vertex' element")
    return vertices, faces


def _ascii_list_element(path: Path, vals: np.ndarray, pos: int, el: _PlyElement,
                        want: int) -> tuple[np.ndarray | None, np.ndarray | None, int]:
    props = el.properties
    if el.count == 0:
        return np.zeros(0), np.zeros(0, np.int64), pos
    if el.count * len(props) > vals.size - pos:
        raise _fail(path, f"truncated ascii PLY: element '{el.name}' has {el.count} records, "
                          f"{vals.size - pos} values are left")
    # Fast path: one list property, every list as long as the first one.
    lists = [i for i, p in enumerate(props) if p.count_dtype is not None]
    if len(lists) == 1:
        li = lists[0]
        if pos + li >= vals.size:
            raise _fail(path, f"truncated ascii PLY: element '{el.name}' is missing")
        n = vals[pos + li]
        if n >= 0 and n == int(n):
            n = int(n)
            stride = len(props) + n
            total = stride * el.count
            if pos + total <= vals.size:
                block = vals[pos:pos + total].reshape(el.count, stride)
                if np.all(block[:, li] == n):
                    flat = block[:, li + 1:li + 1 + n].reshape(-1) if want == li else None
                    return flat, np.full(el.count, n, dtype=np.int64), pos + total
    # General path.
    lv = vals.tolist()
    size = len(lv)
    chunks: list[list[float]] = []
    counts = np.zeros(el.count, dtype=np.int64)
    for r in range(el.count):
        for i, p in enumerate(props):
            if pos >= size:
                raise _fail(path, f"truncated ascii PLY: element '{el.name}' ends after {r} of {el.count} records")
            if p.count_dtype is None:
                pos += 1
                continue
            n = lv[pos]
            if n < 0 or n != int(n):
                raise _fail(path, f"bad list length {n!r} in ascii PLY element '{el.name}' record {r}")
            n = int(n)
            if pos + 1 + n > size:
                raise _fail(path, f"truncated ascii PLY: element '{el.name}' ends after {r} of {el.count} records")
            if i == want:
                chunks.append(lv[pos + 1:pos + 1 + n])
                counts[r] = n
            pos += 1 + n
    if want < 0:
        return None, None, pos
    flat = np.array([x for c in chunks for x in c], dtype=np.float64)
    return flat, counts, pos


# ----------------------------------------------------------------------------- OFF


def _strip_comments(text: str) -> list[str]:
    out = []
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            out.append(line)
    return out


def _read_off(path: Path, data: bytes) -> Mesh:
    lines = _strip_comments(_decode_text(path, data, "OFF"))
    if not lines:
        raise _fail(path, "no data in the OFF file")
    first = lines[0].split()
    key = first[0]
    if not key.upper().endswith("OFF"):
        raise _fail(path, f"not an OFF file (first keyword {key[:20]!r})")
    if key.startswith(("4", "n")):
        raise _fail(path, f"unsupported OFF variant {key!r} (only 3D OFF, COFF, NOFF, STOFF)")
    rest = first[1:]
    i = 1
    if not rest:
        if len(lines) < 2:
            raise _fail(path, "OFF file has no counts line")
        rest = lines[1].split()
        i = 2
    try:
        nv, nf = int(rest[0]), int(rest[1])
    except (ValueError, IndexError):
        raise _fail(path, f"bad OFF counts line {' '.join(rest)[:60]!r}") from None
    if nv < 0 or nf < 0:
        raise _fail(path, "negative counts in the OFF file")
    if len(lines) < i + nv + nf:
        raise _fail(path, f"truncated OFF file: expected {nv} vertices and {nf} faces, "
                          f"found {len(lines) - i} data lines")
    vertices = _rows_first3(path, lines[i:i + nv], "OFF vertex")
    faces = None
    if nf:
        flines = lines[i + nv:i + nv + nf]
        parsed = _parse_floats(path, "\n".join(flines), "OFF faces")
        # Fast path: every face line "3 a b c" (no colours).
        if parsed.size == 4 * nf and np.all(parsed[::4] == 3) and _uniform_columns(flines, 4):
            flat = parsed.reshape(nf, 4)[:, 1:].reshape(-1)
            counts = np.full(nf, 3, dtype=np.int64)
        else:
            flat_l: list[str] = []
            cl: list[int] = []
            for k, line in enumerate(flines):
                toks = line.split()
                try:
                    n = int(toks[0])
                except ValueError:
                    raise _fail(path, f"bad OFF face line {k + 1}: {line[:60]!r}") from None
                if n < 3 or len(toks) < n + 1:
                    raise _fail(path, f"bad OFF face line {k + 1} (needs at least 3 indices): {line[:60]!r}")
                flat_l.extend(toks[1:n + 1])
                cl.append(n)
            try:
                flat = np.array(flat_l, dtype=np.float64)
            except ValueError:
                raise _fail(path, "bad face index in the OFF file") from None
            counts = np.asarray(cl, dtype=np.int64)
        if np.any(flat != np.round(flat)):
            raise _fail(path, "non-integer face index in the OFF file")
        if flat.size and np.abs(flat).max() > 2**62:
            raise _fail(path, "face index out of range in the OFF file")
        faces = _fan_triangulate(flat.astype(np.int64), counts)
    return _finish(path, vertices, faces)


# ----------------------------------------------------------------------------- STL


def _merge_exact(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unique corners in order of first appearance, and (F, 3) faces into them."""
    corners = corners + 0.0  # -0.0 -> 0.0 so that they merge
    uniq, first, inverse = np.unique(corners, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    return uniq[order], rank[inverse.reshape(-1)].reshape(-1, 3)


def _read_stl(path: Path, data: bytes) -> Mesh:
    binary = False
    if len(data) >= 84:
        n = struct.unpack_from("<I", data, 80)[0]
        if 84 + 50 * n == len(data):
            binary = True
    if not binary and not data.lstrip()[:5].lower() == b"solid":
        if len(data) < 84:
            raise _fail(path, f"not an STL file: {len(data)} bytes is shorter than a binary STL header")
        n = struct.unpack_from("<I", data, 80)[0]
        raise _fail(path, f"truncated or corrupt binary STL: header says {n} triangles "
                          f"({84 + 50 * n} bytes), the file has {len(data)} bytes")
    if binary:
        n = struct.unpack_from("<I", data, 80)[0]
        if n == 0:
            raise _fail(path, "binary STL holds no triangles")
        dt = np.dtype([("normal", "<f4", (3,)), ("v", "<f4", (3, 3)), ("attr", "<u2")])
        tri = np.frombuffer(data, dtype=dt, count=n, offset=84)
        corners = tri["v"].reshape(-1, 3).astype(np.float64)
    else:
        text = _decode_text(path, data, "ascii STL")
        nums = re.findall(r"^\s*vertex\s+(\S+)\s+(\S+)\s+(\S+)", text, flags=re.MULTILINE | re.IGNORECASE)
        if not nums:
            raise _fail(path, "ascii STL holds no 'vertex' lines")
        if len(nums) % 3:
            raise _fail(path, f"ascii STL has {len(nums)} vertex lines, not a multiple of 3 (truncated?)")
        try:
            corners = np.array(nums, dtype=np.float64)
        except ValueError:
            raise _fail(path, "bad number in an ascii STL vertex line") from None
    if not np.isfinite(corners).all():
        raise _fail(path, "STL triangles have NaN or infinite coordinates")
    vertices, faces = _merge_exact(corners)
    return _finish(path, vertices, faces)


# ----------------------------------------------------------------------------- XYZ


def _read_xyz(path: Path, data: bytes) -> Mesh:
    lines = _strip_comments(_decode_text(path, data, "XYZ"))
    lines = [line.replace(",", " ") for line in lines]
    if not lines:
        raise _fail(path, "no points in the XYZ file")
    return _finish(path, _rows_first3(path, lines, "XYZ point"), None)


_READERS: dict[str, Callable[[Path, bytes], Mesh]] = {
    ".obj": _read_obj, ".ply": _read_ply, ".off": _read_off, ".stl": _read_stl, ".xyz": _read_xyz,
}


def read_mesh(path: str | os.PathLike[str]) -> Mesh:
    """Read a triangle mesh or point cloud from OBJ, PLY, OFF, STL or XYZ.

    Args:
        path: the file; the format is chosen by its extension (case-insensitive).

    Returns:
        a :class:`Mesh` with ``vertices`` (V, 3) float64 in the file's units and in the file's
        order, ``faces`` (F, 3) int64 0-based (polygons fan-triangulated) or ``None`` for a
        point cloud (PLY without faces, XYZ, OBJ without ``f`` lines), ``source`` = ``path``.

    Raises:
        MeshError: naming the file and the problem (missing, directory, empty, unknown
            extension, malformed or truncated data, NaN/inf coordinates, face index out of
            range, fewer than 3 vertices).
    """
    p = Path(path)
    ext = p.suffix.lower()
    if ext not in _READERS:
        if p.is_dir():
            raise _fail(p, "is a directory, not a mesh file")
        raise _fail(p, f"unknown mesh file extension {ext or '(none)'!r}; supported: "
                       f"{', '.join(SUPPORTED_EXTENSIONS)}")
    data = _read_bytes(p)
    try:
        return _READERS[ext](p, data)
    except MeshError:
        raise
    except (ValueError, IndexError, OverflowError, struct.error, MemoryError, UnicodeError) as exc:
        # A last line of defence: any parsing surprise is still the file's fault.
        raise _fail(p, f"cannot parse {ext[1:].upper()} data ({type(exc).__name__}: {exc})") from exc


# ----------------------------------------------------------------------------- writing


def _atomic_write(path: Path, payload: bytes) -> None:
    path = Path(path)
    directory = path.parent if str(path.parent) else Path(".")
    if not directory.is_dir():
        raise _fail(path, f"cannot write: directory {directory} does not exist")
    try:
        atomic_write_bytes(path, payload)
    except OSError as exc:
        raise _fail(path, f"cannot write: {exc.strerror or exc}") from exc


def _fmt_rows(prefix: str, arr: np.ndarray, fmt: str) -> str:
    """'prefix a b c\\n' for every row of arr, formatted in C (no per-row Python)."""
    if arr.size == 0:
        return ""
    n, k = arr.shape
    line = prefix + " ".join([fmt] * k) + "\n"
    return (line * n) % tuple(arr.ravel().tolist())


def _float_fmt(vertices: np.ndarray) -> str:
    return "%.9g" if _is_float32_exact(vertices) else "%.17g"


def _is_float32_exact(vertices: np.ndarray) -> bool:
    with np.errstate(over="ignore"):
        return bool(np.array_equal(vertices.astype(np.float32).astype(np.float64), vertices))


def _write_obj(mesh: Mesh, ascii: bool) -> bytes:
    parts = ["# written by scantalk\n", _fmt_rows("v ", mesh.vertices, _float_fmt(mesh.vertices))]
    if mesh.faces is not None and len(mesh.faces):
        parts.append(_fmt_rows("f ", mesh.faces + 1, "%d"))
    return "".join(parts).encode("ascii")


def _write_off(mesh: Mesh, ascii: bool) -> bytes:
    faces = mesh.faces if mesh.faces is not None else np.zeros((0, 3), np.int64)
    parts = ["OFF\n", f"{mesh.num_vertices} {len(faces)} 0\n",
             _fmt_rows("", mesh.vertices, _float_fmt(mesh.vertices)), _fmt_rows("3 ", faces, "%d")]
    return "".join(parts).encode("ascii")


def _write_xyz(mesh: Mesh, ascii: bool) -> bytes:
    return _fmt_rows("", mesh.vertices, _float_fmt(mesh.vertices)).encode("ascii")


def _write_ply(mesh: Mesh, ascii: bool) -> bytes:
    v = mesh.vertices
    faces = mesh.faces if mesh.faces is not None else np.zeros((0, 3), np.int64)
    f32 = _is_float32_exact(v)
    ptype = "float" if f32 else "double"
    fmt = "ascii" if ascii else "binary_little_endian"
    header = [f"ply\nformat {fmt} 1.0\ncomment written by scantalk\nelement vertex {len(v)}\n",
              f"property {ptype} x\nproperty {ptype} y\nproperty {ptype} z\n"]
    if len(faces):
        header.append(f"element face {len(faces)}\nproperty list uchar int vertex_indices\n")
    header.append("end_header\n")
    head = "".join(header).encode("ascii")
    if ascii:
        body = _fmt_rows("", v, "%.9g" if f32 else "%.17g") + _fmt_rows("3 ", faces, "%d")
        return head + body.encode("ascii")
    vb = v.astype("<f4" if f32 else "<f8").tobytes()
    if not len(faces):
        return head + vb
    if faces.max() > np.iinfo(np.int32).max:
        raise MeshError(f"{mesh.name}: too many vertices for a PLY int32 index")
    rec = np.empty(len(faces), dtype=np.dtype([("n", "u1"), ("i", "<i4", (3,))]))
    rec["n"] = 3
    rec["i"] = faces
    return head + vb + rec.tobytes()


def _write_stl(mesh: Mesh, ascii: bool) -> bytes:
    if mesh.is_point_cloud:
        raise MeshError(f"{mesh.name}: STL stores triangles; this mesh is a point cloud (write PLY or XYZ)")
    tri = mesh.vertices[mesh.faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.divide(n, norm, out=np.zeros_like(n), where=norm > 0)
    if ascii:
        rows = np.concatenate([n, tri.reshape(-1, 9)], axis=1)
        block = ("facet normal %.9g %.9g %.9g\n outer loop\n  vertex %.17g %.17g %.17g\n"
                 "  vertex %.17g %.17g %.17g\n  vertex %.17g %.17g %.17g\n endloop\nendfacet\n")
        body = (block * len(rows)) % tuple(rows.ravel().tolist())
        return ("solid scantalk\n" + body + "endsolid scantalk\n").encode("ascii")
    dt = np.dtype([("normal", "<f4", (3,)), ("v", "<f4", (3, 3)), ("attr", "<u2")])
    rec = np.zeros(len(tri), dtype=dt)
    rec["normal"] = n
    rec["v"] = tri
    header = b"binary STL written by scantalk".ljust(80, b" ")
    return header + struct.pack("<I", len(tri)) + rec.tobytes()


_WRITERS: dict[str, Callable[[Mesh, bool], bytes]] = {
    ".obj": _write_obj, ".ply": _write_ply, ".off": _write_off, ".stl": _write_stl, ".xyz": _write_xyz,
}


def write_mesh(path: str | os.PathLike[str], mesh: Mesh, *, ascii: bool = False) -> None:
    """Write ``mesh`` to ``path`` atomically (temporary file in the same folder + ``os.replace``).

    The format is chosen by the extension: ``.ply`` (binary little-endian unless ``ascii=True``),
    ``.obj`` (1-based faces), ``.off``, ``.stl`` (binary unless ``ascii=True``; triangles only,
    vertices are not shared in STL) or ``.xyz`` (points only; faces are not stored).
    Coordinates are written as float32 when that is exact (e.g. a mesh read from a float PLY),
    otherwise as float64 (17 significant digits in text), so ``read_mesh(write_mesh(m))``
    returns exactly ``m.vertices`` and ``m.faces`` (except for STL, which merges coincident
    corners; binary STL rounds to float32).

    Raises:
        MeshError: unknown extension, a missing folder, or a point cloud written as STL.
    """
    p = Path(path)
    ext = p.suffix.lower()
    if ext not in _WRITERS:
        raise _fail(p, f"unknown mesh file extension {ext or '(none)'!r}; supported: "
                       f"{', '.join(SUPPORTED_EXTENSIONS)}")
    if not isinstance(mesh, Mesh):
        raise MeshError(f"{p}: write_mesh needs a Mesh, got {type(mesh).__name__}")
    _atomic_write(p, _WRITERS[ext](mesh, ascii))

"""A small reader and writer of PCD point clouds (the forms PCL and Open3D write).

Handles DATA ascii, binary and binary_compressed (LZF, column-major after decompression), fields of
any PCD TYPE/SIZE/COUNT, and colour either as one packed ``rgb``/``rgba`` field (float- or uint-typed,
0x00RRGGBB) or as separate ``r``, ``g``, ``b`` fields (uint8, or float in [0, 1] as Open3D writes them).
"""

from __future__ import annotations

import struct
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vogs_cp.scenarios.errors import ScenarioError

_NUMPY_TYPES = {
    ("F", 4): np.float32,
    ("F", 8): np.float64,
    ("U", 1): np.uint8,
    ("U", 2): np.uint16,
    ("U", 4): np.uint32,
    ("U", 8): np.uint64,
    ("I", 1): np.int8,
    ("I", 2): np.int16,
    ("I", 4): np.int32,
    ("I", 8): np.int64,
}


@dataclass(frozen=True)
class PointCloud:
    """One PCD file: xyz [N, 3] float32, colours uint8 [N, 3] (r, g, b) or None, and every raw field."""

    points: np.ndarray  # [N, 3] float32
    colors: np.ndarray | None  # [N, 3] uint8
    fields: Mapping[str, np.ndarray]  # name -> [N] or [N, COUNT]

    def __len__(self) -> int:
        return int(self.points.shape[0])


def lzf_decompress(data: bytes, expected_size: int) -> bytes:
    """Decompress an LZF stream (liblzf format, as PCL writes it) of known decompressed size."""
    out = bytearray()
    i, n = 0, len(data)
    while i < n:
        ctrl = data[i]
        i += 1
        if ctrl < 32:
            run = ctrl + 1
            if i + run > n:
                raise ValueError("LZF literal run goes past the end of the data")
            out += data[i : i + run]
            i += run
            continue
        length = ctrl >> 5
        if length == 7:
            if i >= n:
                raise ValueError("LZF back-reference length byte is missing")
            length += data[i]
            i += 1
        if i >= n:
            raise ValueError("LZF back-reference offset byte is missing")
        offset = ((ctrl & 0x1F) << 8) + data[i] + 1
        i += 1
        length += 2
        start = len(out) - offset
        if start < 0:
            raise ValueError("LZF back-reference points before the start of the data")
        if offset >= length:
            out += out[start : start + length]
        else:  # overlapping copy repeats the last `offset` bytes
            for k in range(length):
                out.append(out[start + k])
    if len(out) != expected_size:
        raise ValueError(f"LZF data decompressed to {len(out)} bytes, the header says {expected_size}")
    return bytes(out)


@dataclass(frozen=True)
class _Header:
    fields: tuple[str, ...]
    sizes: tuple[int, ...]
    types: tuple[str, ...]
    counts: tuple[int, ...]
    n_points: int
    data: str


def _parse_header(raw: bytes, path: Path) -> tuple[_Header, int]:
    """-> (header, byte offset of the data)."""
    values: dict[str, list[str]] = {}
    pos = 0
    while True:
        end = raw.find(b"\n", pos)
        if end < 0:
            raise ScenarioError(f"{path}: PCD header has no DATA line")
        line = raw[pos:end].decode("ascii", errors="replace").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *rest = line.split()
        values[key.upper()] = rest
        if key.upper() == "DATA":
            break
    try:
        fields = tuple(values["FIELDS"])
        sizes = tuple(int(v) for v in values["SIZE"])
        types = tuple(v.upper() for v in values["TYPE"])
        counts = tuple(int(v) for v in values.get("COUNT", ["1"] * len(fields)))
        if "POINTS" in values:
            n_points = int(values["POINTS"][0])
        else:
            n_points = int(values["WIDTH"][0]) * int(values.get("HEIGHT", ["1"])[0])
        data = values["DATA"][0].lower()
    except (KeyError, IndexError, ValueError) as exc:
        raise ScenarioError(f"{path}: PCD header is missing or has a bad {exc}") from None
    if not (len(fields) == len(sizes) == len(types) == len(counts)):
        raise ScenarioError(f"{path}: PCD header FIELDS, SIZE, TYPE and COUNT differ in length")
    for t, s, f in zip(types, sizes, fields):
        if (t, s) not in _NUMPY_TYPES:
            raise ScenarioError(f"{path}: PCD field {f!r} has unsupported TYPE {t} SIZE {s}")
    if data not in ("ascii", "binary", "binary_compressed"):
        raise ScenarioError(f"{path}: PCD DATA {data!r} is not ascii, binary or binary_compressed")
    return _Header(fields, sizes, types, counts, n_points, data), pos


def _record_dtype(h: _Header) -> np.dtype:
    return np.dtype(
        [
            (f"f{k}_{name}", np.dtype(_NUMPY_TYPES[(t, s)]).newbyteorder("<"), (c,) if c > 1 else ())
            for k, (name, t, s, c) in enumerate(zip(h.fields, h.types, h.sizes, h.counts))
        ]
    )


def _read_columns(h: _Header, body: bytes, path: Path) -> dict[str, np.ndarray]:
    n = h.n_points
    cols: dict[str, np.ndarray] = {}
    if h.data == "binary":
        dtype = _record_dtype(h)
        if len(body) < n * dtype.itemsize:
            raise ScenarioError(f"{path}: PCD binary data holds {len(body)} bytes, {n} points need {n * dtype.itemsize}")
        rec = np.frombuffer(body, dtype=dtype, count=n)
        for k, name in enumerate(h.fields):
            cols[name] = np.array(rec[f"f{k}_{name}"])
    elif h.data == "binary_compressed":
        if len(body) < 8:
            raise ScenarioError(f"{path}: PCD binary_compressed data has no size header")
        comp_size, raw_size = struct.unpack("<II", body[:8])
        try:
            raw = lzf_decompress(body[8 : 8 + comp_size], raw_size)
        except ValueError as exc:
            raise ScenarioError(f"{path}: PCD binary_compressed data is corrupt: {exc}") from None
        offset = 0
        for name, t, s, c in zip(h.fields, h.types, h.sizes, h.counts):
            dt = np.dtype(_NUMPY_TYPES[(t, s)]).newbyteorder("<")
            nbytes = n * c * s
            if offset + nbytes > len(raw):
                raise ScenarioError(f"{path}: PCD binary_compressed data is too short for field {name!r}")
            arr = np.frombuffer(raw, dtype=dt, count=n * c, offset=offset)
            cols[name] = np.array(arr.reshape(n, c) if c > 1 else arr)
            offset += nbytes
    else:
        text = body.decode("ascii", errors="replace").split()
        width = sum(h.counts)
        if len(text) < n * width:
            raise ScenarioError(f"{path}: PCD ascii data holds {len(text)} values, {n} points need {n * width}")
        table = np.array(text[: n * width], dtype=np.float64).reshape(n, width) if n else np.zeros((0, width))
        col = 0
        for name, t, s, c in zip(h.fields, h.types, h.sizes, h.counts):
            vals = table[:, col : col + c]
            col += c
            dt = _NUMPY_TYPES[(t, s)]
            # float-packed rgb must keep its bit pattern: go through float32, never through an integer cast
            arr = vals.astype(dt) if t == "F" else np.rint(vals).astype(dt)
            cols[name] = arr if c > 1 else arr[:, 0]
    return cols


def _colors(cols: Mapping[str, np.ndarray], h: _Header) -> np.ndarray | None:
    for name in ("rgb", "rgba"):
        if name in cols:
            packed = np.ascontiguousarray(cols[name])
            if packed.dtype.itemsize != 4:
                return None
            bits = packed.view(np.uint32)
            return np.stack([(bits >> 16) & 0xFF, (bits >> 8) & 0xFF, bits & 0xFF], axis=-1).astype(np.uint8)
    if all(c in cols for c in ("r", "g", "b")):
        chans = []
        for c in ("r", "g", "b"):
            v = cols[c]
            if np.issubdtype(v.dtype, np.floating):
                v = np.rint(np.clip(v, 0.0, 1.0) * 255.0) if v.size == 0 or v.max() <= 1.0 else np.rint(v)
            chans.append(np.clip(v, 0, 255).astype(np.uint8))
        return np.stack(chans, axis=-1)
    return None


def read_pcd(path: str | Path) -> PointCloud:
    """Read a .pcd file; raises ScenarioError naming the file on anything malformed."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot read point cloud ({exc.strerror or exc})") from None
    header, start = _parse_header(raw, path)
    cols = _read_columns(header, raw[start:], path)
    if not all(c in cols for c in ("x", "y", "z")):
        raise ScenarioError(f"{path}: PCD has no x, y, z fields (fields: {' '.join(header.fields)})")
    xyz = np.stack([cols["x"], cols["y"], cols["z"]], axis=-1).astype(np.float32)
    return PointCloud(points=xyz, colors=_colors(cols, header), fields=cols)


def pack_rgb_float(rgb: np.ndarray) -> np.ndarray:
    """uint8 [N, 3] -> float32 [N] with the bits 0x00RRGGBB (PCL's packed rgb)."""
    rgb = np.asarray(rgb, dtype=np.uint32)
    bits = (rgb[:, 0] << 16) | (rgb[:, 1] << 8) | rgb[:, 2]
    return bits.astype(np.uint32).view(np.float32)


def write_pcd(path: str | Path, columns: Mapping[str, np.ndarray], *, data: str = "binary") -> None:
    """Write [N] columns (float32, uint8/16/32 or int32) as a PCD v0.7 file, DATA binary or ascii."""
    names = list(columns)
    arrays = [np.ascontiguousarray(columns[k]) for k in names]
    n = int(arrays[0].shape[0]) if arrays else 0
    codes = {np.dtype(v): (t, s) for (t, s), v in _NUMPY_TYPES.items()}
    types = [codes[a.dtype] for a in arrays]
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
        f"FIELDS {' '.join(names)}\nSIZE {' '.join(str(s) for _, s in types)}\n"
        f"TYPE {' '.join(t for t, _ in types)}\nCOUNT {' '.join('1' for _ in names)}\n"
        f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n"
    )
    if data == "binary":
        rec = np.empty(n, dtype=[(k, a.dtype.newbyteorder("<")) for k, a in zip(names, arrays)])
        for k, a in zip(names, arrays):
            rec[k] = a
        body = rec.tobytes()
    elif data == "ascii":
        fmt = ["%.9g" if a.dtype.kind == "f" else "%d" for a in arrays]
        lines = [" ".join(f % v for f, v in zip(fmt, vals)) for vals in zip(*arrays)]
        body = ("\n".join(lines) + ("\n" if lines else "")).encode("ascii")
    else:
        raise ValueError(f"write_pcd supports DATA binary or ascii, got {data!r}")
    Path(path).write_bytes(header.encode("ascii") + body)

"""Point clouds in and out: PLY (binary or ASCII), LAS, LAZ and E57, read in chunks.

Survey coordinates (UTM eastings of 500 000 m, northings of 7 000 000 m) do not fit float32
with millimetres to spare (float32 steps by 0.5 m at 7e6), so every reader subtracts a
coordinate offset in float64 before anything becomes float32: points are kept as float32
*local* coordinates plus one float64 offset (metres). Float32 keeps ≤ 0.03 mm at 300 m from
the offset.

Per-point confidence (paper 000 §Primitive Fitting: "the number of image pairs that
contributed") is read from a PLY property or LAS extra dimension named `confidence` (also
`scalar_confidence`, `conf`, `c`).
"""

from __future__ import annotations

import os
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from services.errors import InvalidInput

FORMATS = ("ply", "las", "laz", "e57")
CONFIDENCE_NAMES = ("confidence", "scalar_confidence", "conf", "c")
CHUNK_POINTS = 1_000_000

_PLY_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}


@dataclass(frozen=True)
class CloudInfo:
    format: str  # ply | las | laz | e57
    n_points: int  # E57: valid and invalid points (invalid ones are skipped when read)
    has_color: bool
    has_confidence: bool
    has_intensity: bool = False
    scans: tuple[dict, ...] = ()  # E57: each scan's name, pose and scanner origin (WCS)


@dataclass
class Cloud:
    xyz: np.ndarray  # (n, 3) float32, local metres: world = xyz + offset
    offset: np.ndarray  # (3,) float64 metres
    colors: np.ndarray | None  # (n, 3) uint8
    confidence: np.ndarray | None  # (n,) float32
    format: str
    intensity: np.ndarray | None = None  # (n,) uint16 (LAS intensity; E57 scaled to 0..65535)

    @property
    def n_points(self) -> int:
        return len(self.xyz)


def _bad(detail: str) -> InvalidInput:
    return InvalidInput(detail, field="file")


def sniff_format(path: Path) -> str:
    """'ply', 'las', 'laz' or 'e57' from the file's first bytes (never from its name)."""
    with open(path, "rb") as f:
        head = f.read(8)
    if head == b"ASTM-E57":
        return "e57"
    head = head[:4]
    if head == b"ply\n" or head[:3] == b"ply" and head[3:4] in (b"\r", b"\n"):
        return "ply"
    if head == b"LASF":
        with open(path, "rb") as f:
            f.seek(104)
            fmt = f.read(1)
        if len(fmt) != 1:
            raise _bad("the LAS header is truncated")
        return "laz" if fmt[0] & 0x80 else "las"
    raise _bad(
        "the file is neither PLY ('ply' magic), LAS/LAZ ('LASF' signature) nor E57 ('ASTM-E57')"
    )


# ------------------------------------------------------------------------------ PLY


@dataclass(frozen=True)
class _PlyHeader:
    encoding: str  # ascii | binary_little_endian | binary_big_endian
    header_bytes: int
    elements: list[tuple[str, int, list[tuple[str, str | None, str]]]]  # name, count, props


def _ply_header(path: Path) -> _PlyHeader:
    lines: list[str] = []
    size = 0
    with open(path, "rb") as f:
        while True:
            raw = f.readline(4096)
            if not raw:
                raise _bad("the PLY header never ends ('end_header' missing)")
            size += len(raw)
            line = raw.decode("ascii", "replace").strip()
            lines.append(line)
            if line == "end_header":
                break
            if size > 1 << 20:
                raise _bad("the PLY header is longer than 1 MiB")
    encoding = ""
    elements: list[tuple[str, int, list[tuple[str, str | None, str]]]] = []
    for line in lines[1:]:
        parts = line.split()
        if not parts or parts[0] in ("comment", "obj_info", "end_header"):
            continue
        if parts[0] == "format" and len(parts) >= 2:
            encoding = parts[1]
        elif parts[0] == "element" and len(parts) == 3:
            try:
                elements.append((parts[1], int(parts[2]), []))
            except ValueError as exc:
                raise _bad(f"bad PLY element line {line!r}") from exc
        elif parts[0] == "property" and elements:
            if parts[1] == "list" and len(parts) == 5:
                elements[-1][2].append((parts[4], parts[2], parts[3]))
            elif len(parts) == 3 and parts[1] in _PLY_TYPES:
                elements[-1][2].append((parts[2], None, parts[1]))
            else:
                raise _bad(f"bad PLY property line {line!r}")
    if encoding not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise _bad(f"unknown PLY format {encoding!r}")
    if not elements or elements[0][0] != "vertex":
        raise _bad("the PLY file has no leading 'vertex' element")
    names = {p[0] for p in elements[0][2]}
    if not {"x", "y", "z"} <= names:
        raise _bad("the PLY vertices have no x, y, z properties")
    return _PlyHeader(encoding, size, elements)


def _ply_vertex_dtype(header: _PlyHeader) -> np.dtype:
    order = "<" if header.encoding == "binary_little_endian" else ">"
    props = header.elements[0][2]
    if any(p[1] is not None for p in props):
        raise _bad("list properties on PLY vertices are not supported")
    return np.dtype([(name, order + _PLY_TYPES[t]) for name, _, t in props])


def _inspect_ply(path: Path) -> CloudInfo:
    header = _ply_header(path)
    name, count, props = header.elements[0]
    names = {p[0] for p in props}
    if header.encoding != "ascii":
        dtype = _ply_vertex_dtype(header)
        need = header.header_bytes + count * dtype.itemsize
        have = os.path.getsize(path)
        if have < need:
            raise _bad(
                f"the PLY file is truncated: {count:,} vertices need {need:,} bytes, "
                f"the file has {have:,}"
            )
    return CloudInfo(
        "ply",
        count,
        has_color=_color_names(names) is not None,
        has_confidence=_confidence_name(names) is not None,
    )


def _color_names(names: set[str]) -> tuple[str, str, str] | None:
    for triple in (
        ("red", "green", "blue"),
        ("r", "g", "b"),
        ("diffuse_red", "diffuse_green", "diffuse_blue"),
    ):
        if set(triple) <= names:
            return triple
    return None


def _confidence_name(names: set[str] | list[str]) -> str | None:
    lower = {n.lower(): n for n in names}
    for candidate in CONFIDENCE_NAMES:
        if candidate in lower:
            return lower[candidate]
    return None


def _to_uint8(channel: np.ndarray) -> np.ndarray:
    if channel.dtype == np.uint8:
        return channel
    c = np.asarray(channel)
    if np.issubdtype(c.dtype, np.floating):
        top = 1.0 if c.size and float(np.nanmax(c)) <= 1.0 else 255.0
        return np.clip(np.rint(c / top * 255.0), 0, 255).astype(np.uint8)
    return (c >> 8).astype(np.uint8) if c.size and int(c.max()) > 255 else c.astype(np.uint8)


@dataclass
class Chunk:
    """One block of points as read: world coordinates in float64 (before any shift)."""

    xyz: np.ndarray  # (m, 3) float64 world metres
    colors: np.ndarray | None  # (m, 3) uint8
    confidence: np.ndarray | None  # (m,) float32
    intensity: np.ndarray | None  # (m,) uint16

    def __len__(self) -> int:
        return len(self.xyz)


@dataclass
class RawChunk:
    """One block of LAS/LAZ points as stored: integer coordinates (world = X × scale +
    offset), 16-bit colour channels; what a streamed range needs, with no (m, 3) float64
    array (issue 17: the range pass touches every point of the cloud)."""

    X: np.ndarray  # (m,) int32, and Y, Z
    Y: np.ndarray
    Z: np.ndarray
    scales: np.ndarray  # (3,) float64
    offsets: np.ndarray  # (3,) float64
    rgb16: tuple[np.ndarray, np.ndarray, np.ndarray] | None  # (m,) uint16 each
    confidence: np.ndarray | None  # (m,) float32
    intensity: np.ndarray | None  # (m,) uint16

    def __len__(self) -> int:
        return len(self.X)

    def local_columns(self, offset: np.ndarray) -> list[np.ndarray]:
        """x, y, z minus `offset` as float64 columns of the float32 local values: the very
        numbers `_iter_las` then `Collector`/the range pass make ((X·s + o) − offset, rounded
        to float32), column by column."""
        return [
            (((c * self.scales[j]) + self.offsets[j]) - offset[j])
            .astype(np.float32)
            .astype(np.float64)
            for j, c in enumerate((self.X, self.Y, self.Z))
        ]

    def local_float32(self, offset: np.ndarray) -> np.ndarray:
        """(m, 3) float32 local coordinates: the numbers of `local_columns`, as `Chunk`s give
        them ((X·s + o) − offset, then float32)."""
        out = np.empty((len(self.X), 3), np.float32)
        for j, c in enumerate((self.X, self.Y, self.Z)):
            out[:, j] = ((c * self.scales[j]) + self.offsets[j]) - offset[j]
        return out

    def colors(self) -> np.ndarray | None:
        """(m, 3) uint8 as `Chunk.colors` (16-bit channels above 255 shifted down)."""
        if self.rgb16 is None:
            return None
        return np.stack([_to_uint8(c) for c in self.rgb16], axis=1)


@dataclass
class ChunkSource:
    """A cloud read chunk by chunk: `chunks()` may be called again for another pass.
    `offset` is known from the header (LAS) or fixed from the first chunk (`local_offset`)."""

    path: Path
    info: CloudInfo
    header_offset: np.ndarray | None
    chunk_points: int

    def chunks(
        self, start: int = 0, stop: int | None = None, *, coordinates_only: bool = False
    ) -> Iterator[Chunk]:
        """The points `[start, stop)` in chunks (a point range: LAS/LAZ seek to it, LAZ
        through its chunk table; PLY maps it; E57 scans cannot seek, so an E57 source is read
        whole: `seekable`). `coordinates_only`: xyz and confidence are all the caller needs
        (a LAZ file then decompresses only those layers: lazrs' selective decompression;
        colours and intensity come back None)."""
        stop = self.info.n_points if stop is None else min(stop, self.info.n_points)
        if self.info.format == "e57":
            if start != 0 or stop != self.info.n_points:
                raise ValueError("an E57 source is read whole (its scans cannot seek)")
            yield from _iter_e57(self.path, self.chunk_points)
            return
        yield from self.blocks([(start, stop)], coordinates_only=coordinates_only)

    def blocks(
        self, blocks: list[tuple[int, int]], *, coordinates_only: bool = False
    ) -> Iterator[Chunk]:
        """The points of several ranges `[a, b)` in turn, from one open file (LAS, LAZ,
        binary PLY)."""
        fmt = self.info.format
        if fmt == "ply":
            yield from _iter_ply(self.path, self.chunk_points, blocks)
        elif fmt == "e57":
            raise ValueError("an E57 source is read whole (its scans cannot seek)")
        else:
            yield from _iter_las(
                self.path, fmt, self.chunk_points, blocks, coordinates_only=coordinates_only
            )

    def raw_chunks(
        self, blocks: list[tuple[int, int]], *, coordinates_only: bool = False
    ) -> Iterator[RawChunk]:
        """The points of the ranges `blocks` of a LAS/LAZ file as stored (`RawChunk`),
        decoding only the dimensions used (coordinates, colour, intensity, extra bytes;
        `coordinates_only`: coordinates and extra bytes — lazrs' selective decompression
        skips the rest)."""
        if self.info.format not in ("las", "laz"):
            raise ValueError("raw chunks come from LAS/LAZ files only")
        yield from _iter_las_raw(
            self.path, self.info, self.chunk_points, blocks, coordinates_only=coordinates_only
        )

    @property
    def seekable(self) -> bool:
        return self.info.format != "e57"


def local_offset(header_offset: np.ndarray | None, first: np.ndarray) -> np.ndarray:
    """The local frame's offset: the header's (LAS: floor of its minimum) or the floor of the
    first chunk's minimum, whole metres (module doc)."""
    if header_offset is not None:
        return header_offset
    return np.floor(first.min(axis=0)) if len(first) else np.zeros(3)


class _Collector:
    """Accumulates chunks: the offset is fixed from the first chunk (whole metres), then each
    chunk is shifted in float64 and only then stored as float32."""

    def __init__(self, n: int, offset: np.ndarray | None, info: CloudInfo):
        self.xyz = np.empty((n, 3), np.float32)
        self.colors = np.empty((n, 3), np.uint8) if info.has_color else None
        self.confidence = np.empty(n, np.float32) if info.has_confidence else None
        self.intensity = np.empty(n, np.uint16) if info.has_intensity else None
        self.offset = offset
        self.i = 0

    def add(self, chunk: Chunk) -> None:
        m = len(chunk)
        if m == 0:
            return
        if self.offset is None:
            self.offset = local_offset(None, chunk.xyz)
        if self.i + m > len(self.xyz):
            raise _bad("the file holds more points than its header says")
        self.xyz[self.i : self.i + m] = chunk.xyz - self.offset
        for name in ("colors", "confidence", "intensity"):
            dest = getattr(self, name)
            if dest is not None:
                dest[self.i : self.i + m] = getattr(chunk, name)
        self.i += m

    def cloud(self, fmt: str, *, exact: bool = True) -> Cloud:
        if exact and self.i != len(self.xyz):
            raise _bad(f"the file is truncated: {self.i:,} of {len(self.xyz):,} points read")
        if self.i == 0:
            raise _bad("the file holds no valid points")
        offset = self.offset if self.offset is not None else np.zeros(3)
        cut = slice(0, self.i)
        return Cloud(
            self.xyz[cut],
            offset,
            None if self.colors is None else self.colors[cut],
            None if self.confidence is None else self.confidence[cut],
            fmt,
            None if self.intensity is None else self.intensity[cut],
        )


def _finite(xyz: np.ndarray) -> np.ndarray:
    if not np.all(np.isfinite(xyz)):
        raise _bad("the file holds non-finite coordinates")
    return xyz


def _iter_ply(
    path: Path, chunk_points: int, blocks: list[tuple[int, int]] | None = None
) -> Iterator[Chunk]:
    info = _inspect_ply(path)
    header = _ply_header(path)
    props = header.elements[0][2]
    names = [p[0] for p in props]
    color = _color_names(set(names))
    conf = _confidence_name(names)

    def take(block: np.ndarray) -> Chunk:
        xyz = np.stack([block["x"], block["y"], block["z"]], axis=1).astype(np.float64)
        colors = (
            np.stack([_to_uint8(block[c]) for c in color], axis=1) if color is not None else None
        )
        confidence = block[conf].astype(np.float32) if conf is not None else None
        return Chunk(_finite(xyz), colors, confidence, None)

    blocks = [(0, info.n_points)] if blocks is None else blocks
    if header.encoding == "ascii":
        if blocks != [(0, info.n_points)]:
            raise ValueError("an ASCII PLY file is read whole")
        dtype = np.dtype([(n, "f8") for n in names])
        with open(path, "rb") as f:
            f.seek(header.header_bytes)
            remaining = info.n_points
            while remaining > 0:
                k = min(chunk_points, remaining)
                lines = [f.readline() for _ in range(k)]
                try:
                    rows = np.array(
                        [tuple(float(v) for v in ln.split()[: len(names)]) for ln in lines if ln],
                        dtype=dtype,
                    )
                except ValueError as exc:
                    raise _bad(f"bad ASCII PLY vertex line: {exc}") from exc
                if len(rows) < k:
                    raise _bad(
                        f"the PLY file is truncated: {info.n_points - remaining + len(rows):,}"
                        f" of {info.n_points:,} vertices"
                    )
                yield take(rows)
                remaining -= k
        return
    dtype = _ply_vertex_dtype(header)
    data = np.memmap(path, dtype=dtype, mode="r", offset=header.header_bytes, shape=info.n_points)
    try:
        for start, stop in blocks:
            for i in range(start, stop, chunk_points):
                yield take(np.asarray(data[i : min(i + chunk_points, stop)]))
    finally:
        del data


# ------------------------------------------------------------------------------ LAS / LAZ


def _inspect_las(path: Path, fmt: str) -> CloudInfo:
    import laspy

    try:
        with laspy.open(path) as reader:
            header = reader.header
            names = set(header.point_format.dimension_names)
            extra = [d.name for d in header.point_format.extra_dimensions]
            count = int(header.point_count)
            start = int(header.offset_to_point_data)
            record = int(header.point_format.size)
    except Exception as exc:  # noqa: BLE001  (laspy raises many kinds on broken headers)
        raise _bad(f"the {fmt.upper()} header cannot be read: {exc}") from exc
    have = os.path.getsize(path)
    if fmt == "las" and have < start + count * record:
        raise _bad(
            f"the LAS file is truncated: {count:,} points need {start + count * record:,} "
            f"bytes, the file has {have:,}"
        )
    if fmt == "laz" and count:
        with open(path, "rb") as f:
            f.seek(start)
            raw = f.read(8)
        table = struct.unpack("<q", raw)[0] if len(raw) == 8 else -2
        if table == -2 or table > have - 8 or (table != -1 and table < start):
            raise _bad("the LAZ file is truncated (its chunk table lies beyond the end)")
    return CloudInfo(
        fmt,
        count,
        has_color={"red", "green", "blue"} <= names,
        has_confidence=_confidence_name(extra) is not None,
        has_intensity="intensity" in names,
    )


def _las_header_offset(path: Path) -> np.ndarray | None:
    import laspy

    with laspy.open(path) as reader:
        mins = np.asarray(reader.header.mins, dtype=np.float64)
    return np.floor(mins) if np.all(np.isfinite(mins)) else None


def _iter_las(
    path: Path,
    fmt: str,
    chunk_points: int,
    blocks: list[tuple[int, int]] | None = None,
    *,
    coordinates_only: bool = False,
) -> Iterator[Chunk]:
    import laspy

    info = _inspect_las(path, fmt)
    blocks = [(0, info.n_points)] if blocks is None else blocks
    # one decompressing thread: the pipelines spread point ranges over processes instead
    # (lazrs' parallel backend decodes a whole read at once, which costs memory and gains
    # nothing once every core has a range)
    backend = laspy.LazBackend.Lazrs if fmt == "laz" else None
    kwargs: dict[str, Any] = {}
    if fmt == "laz" and coordinates_only:
        sel = laspy.DecompressionSelection
        kwargs["decompression_selection"] = sel.XY_RETURNS_CHANNEL | sel.Z | sel.ALL_EXTRA_BYTES
    with laspy.open(path, laz_backend=backend, **kwargs) as reader:
        header = reader.header
        extra = [d.name for d in header.point_format.extra_dimensions]
        conf = _confidence_name(extra)
        scales = np.asarray(header.scales, dtype=np.float64)
        offsets = np.asarray(header.offsets, dtype=np.float64)
        try:
            for chunk in _las_blocks(reader, fmt, blocks, chunk_points):
                # integers × scale + header offset, in float64, before the local shift
                xyz = np.stack([chunk.X, chunk.Y, chunk.Z], axis=1).astype(np.float64)
                xyz = xyz * scales + offsets
                colors = (
                    np.stack([_to_uint8(np.asarray(chunk[c])) for c in ("red", "green", "blue")], 1)
                    if info.has_color and not coordinates_only
                    else None
                )
                confidence = np.asarray(chunk[conf], dtype=np.float32) if conf else None
                intensity = (
                    None if coordinates_only else np.asarray(chunk.intensity, dtype=np.uint16)
                )
                yield Chunk(_finite(xyz), colors, confidence, intensity)
        except InvalidInput:
            raise
        except Exception as exc:  # noqa: BLE001  (truncated or corrupt point data)
            raise _bad(f"the {fmt.upper()} point data cannot be read: {exc}") from exc


def _las_blocks(
    reader: Any, fmt: str, blocks: list[tuple[int, int]], chunk_points: int
) -> Iterator[Any]:
    at = 0
    for start, stop in blocks:
        if start != at:
            reader.seek(start)  # LAZ: through the chunk table
        left = stop - start
        while left > 0:
            chunk = reader.read_points(min(chunk_points, left))
            if len(chunk) == 0:
                raise _bad(f"the {fmt.upper()} file ends before its header's point count")
            left -= len(chunk)
            yield chunk
        at = stop


def _iter_las_raw(
    path: Path,
    info: CloudInfo,
    chunk_points: int,
    blocks: list[tuple[int, int]],
    *,
    coordinates_only: bool = False,
) -> Iterator[RawChunk]:
    import laspy

    fmt = info.format
    backend = laspy.LazBackend.Lazrs if fmt == "laz" else None
    kwargs: dict[str, Any] = {}
    color = info.has_color and not coordinates_only
    intensity = info.has_intensity and not coordinates_only
    if fmt == "laz":
        sel = laspy.DecompressionSelection
        want = sel.XY_RETURNS_CHANNEL | sel.Z | sel.ALL_EXTRA_BYTES
        if color:
            want |= sel.RGB
        if intensity:
            want |= sel.INTENSITY
        kwargs["decompression_selection"] = want
    with laspy.open(path, laz_backend=backend, **kwargs) as reader:
        header = reader.header
        conf = _confidence_name([d.name for d in header.point_format.extra_dimensions])
        scales = np.asarray(header.scales, dtype=np.float64)
        offsets = np.asarray(header.offsets, dtype=np.float64)
        try:
            for chunk in _las_blocks(reader, fmt, blocks, chunk_points):
                a = chunk.array
                yield RawChunk(
                    a["X"],
                    a["Y"],
                    a["Z"],
                    scales,
                    offsets,
                    (a["red"], a["green"], a["blue"]) if color else None,
                    np.asarray(chunk[conf], dtype=np.float32) if conf else None,
                    a["intensity"] if intensity else None,
                )
        except InvalidInput:
            raise
        except Exception as exc:  # noqa: BLE001  (truncated or corrupt point data)
            raise _bad(f"the {fmt.upper()} point data cannot be read: {exc}") from exc


# ------------------------------------------------------------------------------ E57


def _e57_open(path: Path) -> Any:
    import pye57

    try:
        return pye57.E57(str(path))
    except Exception as exc:  # noqa: BLE001  (libe57 raises E57Exception on any damage)
        raise _bad(f"the E57 file cannot be read (truncated or damaged): {exc}") from exc


def _e57_fields(header: Any) -> tuple[str, list[str]]:
    names = set(header.point_fields)
    if {"cartesianX", "cartesianY", "cartesianZ"} <= names:
        system = "cartesian"
        fields = ["cartesianX", "cartesianY", "cartesianZ"]
    elif {"sphericalRange", "sphericalAzimuth", "sphericalElevation"} <= names:
        system = "spherical"
        fields = ["sphericalRange", "sphericalAzimuth", "sphericalElevation"]
    else:
        raise _bad("an E57 scan has neither cartesian nor spherical coordinates")
    extra = ["intensity", "colorRed", "colorGreen", "colorBlue", f"{system}InvalidState"]
    return system, fields + [f for f in extra if f in names]


def _e57_scan_info(e57: Any, index: int) -> dict:
    header = e57.get_header(index)
    system, fields = _e57_fields(header)
    has_pose = bool(header.has_pose())
    rotation = (
        np.asarray(header.rotation, dtype=np.float64) if has_pose else np.array([1.0, 0, 0, 0])
    )
    translation = (
        np.asarray(header.translation, dtype=np.float64).ravel() if has_pose else np.zeros(3)
    )
    node = header.node
    try:
        name = str(node["name"].value())
    except Exception:  # noqa: BLE001  (the name is optional)
        name = f"scan {index}"
    structured = "rowIndex" in header.point_fields or (
        node.isDefined("indexBounds") and int(node["indexBounds"]["columnMaximum"].value()) > 0
    )
    limits = None
    if node.isDefined("intensityLimits"):
        lim = node["intensityLimits"]
        limits = [float(lim["intensityMinimum"].value()), float(lim["intensityMaximum"].value())]
    return {
        "index": index,
        "name": name,
        "n_points": int(header.point_count),
        "coordinates": system,
        "structured": bool(structured),
        "has_color": "colorRed" in fields,
        "has_intensity": "intensity" in fields,
        "intensity_limits": limits,
        # the pose maps the scan's own frame to the file's (w, x, y, z), the origin is the
        # scanner's position in it
        "rotation_wxyz": rotation.tolist(),
        "origin": translation.tolist(),
    }


def _inspect_e57(path: Path) -> CloudInfo:
    with _e57_open(path) as e57:
        try:
            scans = tuple(_e57_scan_info(e57, i) for i in range(e57.scan_count))
        except InvalidInput:
            raise
        except Exception as exc:  # noqa: BLE001
            raise _bad(f"the E57 scans cannot be read: {exc}") from exc
    return CloudInfo(
        "e57",
        sum(s["n_points"] for s in scans),
        has_color=bool(scans) and all(s["has_color"] for s in scans),
        has_confidence=False,
        has_intensity=bool(scans) and all(s["has_intensity"] for s in scans),
        scans=scans,
    )


def _quat_matrix(q: list[float]) -> np.ndarray:
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _iter_e57(path: Path, chunk_points: int) -> Iterator[Chunk]:
    """Every scan in turn, `chunk_points` records at a time: invalid points skipped, spherical
    coordinates converted (E57 §8.4: azimuth from +x towards +y, elevation up from the xy
    plane), the scan's pose applied (world = R·p + t)."""
    info = _inspect_e57(path)
    with _e57_open(path) as e57:
        for scan in info.scans:
            header = e57.get_header(scan["index"])
            system, fields = _e57_fields(header)
            R = _quat_matrix(scan["rotation_wxyz"])
            t = np.asarray(scan["origin"])
            lim = scan["intensity_limits"]
            try:
                data, buffers = e57.make_buffers(
                    fields, max(1, min(chunk_points, scan["n_points"]))
                )
                reader = header.points.reader(buffers)
            except Exception as exc:  # noqa: BLE001
                raise _bad(f"the E57 scan {scan['name']!r} cannot be read: {exc}") from exc
            try:
                while True:
                    try:
                        m = int(reader.read())
                    except Exception as exc:  # noqa: BLE001  (CRC or truncation)
                        raise _bad(
                            f"the E57 scan {scan['name']!r} point data cannot be read: {exc}"
                        ) from exc
                    if m == 0:
                        break
                    valid = np.ones(m, dtype=bool)
                    state = f"{system}InvalidState"
                    if state in data:
                        valid = data[state][:m] == 0
                    if system == "cartesian":
                        p = np.stack([data[f][:m][valid] for f in fields[:3]], axis=1)
                    else:
                        r, az, el = (data[f][:m][valid].astype(np.float64) for f in fields[:3])
                        ce = np.cos(el)
                        p = np.stack([r * ce * np.cos(az), r * ce * np.sin(az), r * np.sin(el)], 1)
                    xyz = np.asarray(p, dtype=np.float64) @ R.T + t
                    colors = (
                        np.stack(
                            [data[c][:m][valid] for c in ("colorRed", "colorGreen", "colorBlue")], 1
                        ).astype(np.uint8)
                        if info.has_color
                        else None
                    )
                    intensity = None
                    if info.has_intensity:
                        raw = data["intensity"][:m][valid].astype(np.float64)
                        lo, hi = lim if lim else (0.0, 1.0)
                        scaled = (raw - lo) / (hi - lo) if hi > lo else np.zeros_like(raw)
                        intensity = np.clip(np.rint(scaled * 65535), 0, 65535).astype(np.uint16)
                    yield Chunk(_finite(xyz), colors, None, intensity)
            finally:
                reader.close()


# ------------------------------------------------------------------------------ public


def inspect_cloud(path: Path) -> CloudInfo:
    """Format, point count and fields from the header; refuses wrong formats and files
    shorter than their header promises (InvalidInput on `file`)."""
    path = Path(path)
    if os.path.getsize(path) == 0:
        raise _bad("the file is empty")
    fmt = sniff_format(path)
    if fmt == "ply":
        info = _inspect_ply(path)
    elif fmt == "e57":
        info = _inspect_e57(path)
    else:
        info = _inspect_las(path, fmt)
    if info.n_points == 0:
        raise _bad("the file holds no points")
    return info


def open_chunks(path: Path, *, chunk_points: int = CHUNK_POINTS) -> ChunkSource:
    """The cloud as a source of chunks, for passes that never hold it whole."""
    path = Path(path)
    info = inspect_cloud(path)
    offset = _las_header_offset(path) if info.format in ("las", "laz") else None
    return ChunkSource(path, info, offset, chunk_points)


def read_cloud(path: Path, *, chunk_points: int = CHUNK_POINTS) -> Cloud:
    """The whole cloud as float32 local coordinates plus a float64 offset (module doc).
    E57: invalid points are skipped, so the cloud may hold fewer than the header counts."""
    source = open_chunks(path, chunk_points=chunk_points)
    out = _Collector(source.info.n_points, source.header_offset, source.info)
    for chunk in source.chunks():
        out.add(chunk)
    return out.cloud(source.info.format, exact=source.info.format != "e57")


def write_ply(
    path: Path,
    xyz_world: np.ndarray,
    *,
    colors: np.ndarray | None = None,
    confidence: np.ndarray | None = None,
    binary: bool = True,
) -> None:
    """PLY with double coordinates (float PLY cannot hold survey coordinates to the mm)."""
    n = len(xyz_world)
    fields = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    if confidence is not None:
        fields += [("confidence", "<f4")]
    rows = np.empty(n, dtype=np.dtype(fields))
    rows["x"], rows["y"], rows["z"] = (np.asarray(xyz_world, np.float64)[:, i] for i in range(3))
    if colors is not None:
        rows["red"], rows["green"], rows["blue"] = (colors[:, i] for i in range(3))
    if confidence is not None:
        rows["confidence"] = confidence
    ply_types = {"<f8": "double", "u1": "uchar", "<f4": "float"}
    header = ["ply", f"format {'binary_little_endian' if binary else 'ascii'} 1.0"]
    header += [f"element vertex {n}"] + [f"property {ply_types[t]} {name}" for name, t in fields]
    header += ["end_header"]
    with open(path, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        if binary:
            for i in range(0, n, CHUNK_POINTS):
                f.write(rows[i : i + CHUNK_POINTS].tobytes())
        else:
            fmt = " ".join("%.4f" if t.startswith("<f") else "%d" for _, t in fields)
            np.savetxt(f, rows.tolist(), fmt=fmt)


# The export's LAS 1.4 point format: 2 (x, y, z, intensity, colour) or 0 (no colour). It
# carries no GPS time, returns or classification (none is known here), so the 1.4-only
# formats 7/6 would only add bytes the LAZ coder must still code for every point: format 2
# takes 20 % less CPU to compress (issue 17, bench/RESULTS.md) for the same file size.
EXPORT_POINT_FORMAT = {True: 2, False: 0}


def write_las(
    path: Path,
    xyz_local: np.ndarray,
    offset: np.ndarray,
    *,
    colors: np.ndarray | None = None,
    confidence: np.ndarray | None = None,
    extra: dict[str, np.ndarray] | None = None,
    compress: bool = False,
    scale: float = 0.0001,
    intensity: np.ndarray | None = None,
) -> None:
    """LAS 1.4 (LAZ when `compress`), integer coordinates of `scale` metres around `offset`;
    `extra` arrays become extra-bytes dimensions (float32 or float64 as given), written in
    chunks."""
    import laspy

    header = laspy.LasHeader(point_format=EXPORT_POINT_FORMAT[colors is not None], version="1.4")
    header.offsets = np.asarray(offset, dtype=np.float64)
    header.scales = np.array([scale] * 3)
    extras = dict(extra or {})
    if confidence is not None:
        extras["confidence"] = confidence
    header.add_extra_dims(
        [laspy.ExtraBytesParams(name=name, type=np.asarray(a).dtype) for name, a in extras.items()]
    )
    n = len(xyz_local)
    with laspy.open(path, mode="w", header=header, do_compress=compress) as writer:
        for i in range(0, max(n, 1), CHUNK_POINTS):
            sl = slice(i, min(i + CHUNK_POINTS, n))
            rec = laspy.ScaleAwarePointRecord.zeros(sl.stop - sl.start, header=header)
            # integer coordinates straight from the local float32 values: X = (x − o)/scale
            local = np.asarray(xyz_local[sl], dtype=np.float64)
            rec.X, rec.Y, rec.Z = (np.rint(local[:, j] / scale).astype(np.int32) for j in range(3))
            if colors is not None:
                for j, c in enumerate(("red", "green", "blue")):
                    rec[c] = colors[sl, j].astype(np.uint16) * 257
            if intensity is not None:
                rec.intensity = intensity[sl]
            for name, a in extras.items():
                rec[name] = a[sl]
            writer.write_points(rec)


class LasWriter:
    """A LAS 1.4 / LAZ file written chunk by chunk (the streamed export): the same layout as
    `write_las`, records appended with `write(...)`; LAZ chunks compress on every core unless
    `parallel=False`. A LAZ file's chunks hold LAZ_CHUNK_POINTS points each (the last one
    fewer), so files of whole chunks can be joined (`join_las`). `point_format`: the export's
    (EXPORT_POINT_FORMAT) unless given."""

    def __init__(
        self,
        path: Path,
        offset: np.ndarray,
        *,
        colors: bool,
        confidence: bool,
        intensity: bool,
        extra: dict[str, Any],
        compress: bool = False,
        scale: float = 0.0001,
        parallel: bool = True,
        point_format: int | None = None,
    ) -> None:
        import laspy

        self.scale = scale
        fmt = EXPORT_POINT_FORMAT[bool(colors)] if point_format is None else point_format
        self.header = laspy.LasHeader(point_format=fmt, version="1.4")
        self.header.offsets = np.asarray(offset, dtype=np.float64)
        self.header.scales = np.array([scale] * 3)
        names = dict(extra)
        if confidence:
            names["confidence"] = np.float32
        self.header.add_extra_dims(
            [laspy.ExtraBytesParams(name=n, type=np.dtype(t)) for n, t in names.items()]
        )
        # parallel=False where the caller already keeps every core busy (one range each)
        backend = (
            (laspy.LazBackend.LazrsParallel if parallel else laspy.LazBackend.Lazrs)
            if compress
            else None
        )
        self._writer = laspy.open(
            path, mode="w", header=self.header, do_compress=compress, laz_backend=backend
        )
        self._format = self._writer.header.point_format
        self._dtype = self._format.dtype()
        self._gps = "gps_time" in self._dtype.names
        self.n = 0

    def write(
        self,
        xyz_local: np.ndarray | None = None,
        *,
        xyz_int: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
        colors: np.ndarray | None = None,
        rgb16: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
        confidence: np.ndarray | None = None,
        intensity: np.ndarray | None = None,
        extra: dict[str, np.ndarray] | None = None,
    ) -> None:
        """Append points: local float32 coordinates (X = rint(x / scale)) or the integer
        coordinates themselves (`xyz_int`, in this file's scale and offset); colour as
        (m, 3) uint8 (× 257) or 16-bit channels (`rgb16`). The record is built in place, one
        array, and handed to the writer as it is."""
        import laspy

        m = len(xyz_local) if xyz_int is None else len(xyz_int[0])
        if m == 0:
            return
        rec = np.zeros(m, self._dtype)
        if xyz_int is not None:
            rec["X"], rec["Y"], rec["Z"] = xyz_int
        else:
            local = np.asarray(xyz_local, dtype=np.float64)
            for j, c in enumerate("XYZ"):
                rec[c] = np.rint(local[:, j] / self.scale)
        if rgb16 is not None:
            rec["red"], rec["green"], rec["blue"] = rgb16
        elif colors is not None:
            for j, c in enumerate(("red", "green", "blue")):
                np.multiply(colors[:, j], 257, out=rec[c], dtype=np.uint16)
        if confidence is not None:
            rec["confidence"] = confidence
        if intensity is not None:
            rec["intensity"] = intensity
        for name, a in (extra or {}).items():
            rec[name] = a
        points = laspy.PackedPointRecord(rec, self._format)
        self._grow(points)
        self._writer.point_writer.write_points(points)
        self.n += m

    def _grow(self, points: Any) -> None:
        """The header's bounds, counts and extra-byte ranges, as laspy's `LasHeader.grow`
        keeps them; without its np.unique over the return numbers (this writer never sets
        them: every point counts under return 0, which LAS does not tally)."""
        h = self._writer.header
        a = points.array
        h.x_max = max(h.x_max, a["X"].max() * h.x_scale + h.x_offset)
        h.y_max = max(h.y_max, a["Y"].max() * h.y_scale + h.y_offset)
        h.z_max = max(h.z_max, a["Z"].max() * h.z_scale + h.z_offset)
        h.x_min = min(h.x_min, a["X"].min() * h.x_scale + h.x_offset)
        h.y_min = min(h.y_min, a["Y"].min() * h.y_scale + h.y_offset)
        h.z_min = min(h.z_min, a["Z"].min() * h.z_scale + h.z_offset)
        if self._gps:
            h.max_gps_time = max(h.max_gps_time, 0.0)
            h.min_gps_time = min(h.min_gps_time, 0.0)
        h.point_count += len(a)
        vlrs = h.vlrs.get("ExtraBytesVlr")
        if vlrs:
            vlrs[0].grow(points)

    def close(self) -> None:
        self._writer.close()

    def __enter__(self) -> LasWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ------------------------------------------------------------------------------ joining

LAZ_CHUNK_POINTS = 50_000  # laspy/lazrs' default LAZ chunk size (the writers use it)
_HDR_LEGACY_COUNT = 107  # u32, then 5 × u32 by return
_HDR_BOUNDS = 179  # max x, min x, max y, min y, max z, min z (f64)
_HDR_EVLRS = 235  # u64 start of the first EVLR, u32 their number
_HDR_COUNT = 247  # u64, then 15 × u64 by return


def _copy_range(src: Any, dst: Any, start: int, length: int) -> None:
    """`length` bytes of `src` from `start` appended to `dst`: in the kernel where it can
    (os.copy_file_range: no trip through Python's buffers for the export's gigabytes), else
    read and written in 16 MiB blocks."""
    if hasattr(os, "copy_file_range"):
        dst.flush()
        at, out_at, left = start, dst.tell(), length
        try:
            while left > 0:
                done = os.copy_file_range(src.fileno(), dst.fileno(), left, at, out_at)
                if done == 0:
                    raise _bad("a part of the export ends early")
                at, out_at, left = at + done, out_at + done, left - done
            dst.seek(out_at)
            return
        except OSError:
            # another file system or a kernel without it: copy the rest by hand
            dst.seek(out_at)
            start, length = at, left
    src.seek(start)
    left = length
    while left > 0:
        block = src.read(min(left, 1 << 24))
        if not block:
            raise _bad("a part of the export ends early")
        dst.write(block)
        left -= len(block)


def _extra_stats_at(header: bytes) -> list[tuple[int, str]]:
    """Where the ExtraBytes VLR keeps each dimension's min and max in a header (offset of the
    min, struct code of the value), for the dimensions that set them (LAS 1.4 R15 §2.5.2)."""
    at = struct.unpack_from("<H", header, 94)[0]
    out: list[tuple[int, str]] = []
    for _ in range(struct.unpack_from("<I", header, 100)[0]):
        user = header[at + 2 : at + 18].rstrip(b"\0")
        record_id, length = struct.unpack_from("<HH", header, at + 18)
        data = at + 54
        if user == b"LASF_Spec" and record_id == 4:
            for j in range(data, data + length - 191, 192):
                kind, options = header[j + 2], header[j + 3]
                code = "d" if kind in (9, 10) else ("Q" if kind % 2 else "q")
                if options & 0b110 == 0b110 and 1 <= kind <= 10:
                    out.append((j + 64, code))
        at = data + length
    return out


def join_las(parts: list[Path], out: Path) -> int:
    """One LAS 1.4 / LAZ file from parts written by `LasWriter` with the same header (the
    streamed export, one part per point range, in order): the header's counts and bounds
    summed, the point records (LAS) or the compressed chunks and their chunk table (LAZ, every
    part but the last made of whole LAZ_CHUNK_POINTS chunks: LAZ 1.4 chunks are decoded
    independently, so they can be moved as they are). Returns the number of points."""
    with LasJoin(out) as joined:
        for part in parts:
            joined.add(part)
    return joined.total


class LasJoin:
    """`join_las` part by part: `add` appends each part as soon as it is written (in order),
    so the export is joined while later ranges still run; `close` writes the header's
    counts, bounds and extra-byte ranges and the LAZ chunk table."""

    def __init__(self, out: Path) -> None:
        self.out = Path(out)
        self.dst: Any = None
        self.first: dict[str, Any] | None = None  # the first part with points (its header)
        self.header = bytearray()
        self.raw: list[bytes] = []
        self.last_n = 0
        self.total = 0
        self.mins: list[np.ndarray] = []
        self.maxs: list[np.ndarray] = []
        self.table: list[tuple[int, int]] = []
        self.empty: Path | None = None  # a part with no point (the header if all are so)

    @staticmethod
    def _head(part: Path) -> dict[str, Any]:
        import laspy
        import lazrs

        with laspy.open(part) as reader:
            h = reader.header
            if h.number_of_evlrs:
                raise ValueError(f"{part}: EVLRs are not joined")
            vlr = h.vlrs.get("LasZipVlr")
            return {
                "path": part,
                "n": int(h.point_count),
                "start": int(h.offset_to_point_data),
                "mins": np.asarray(h.mins, np.float64),
                "maxs": np.asarray(h.maxs, np.float64),
                "laz": bool(vlr),
                "vlr": lazrs.LazVlr(vlr[0].record_data_bytes()) if vlr else None,
            }

    def add(self, part: Path) -> None:
        import lazrs

        h = self._head(Path(part))
        if h["n"] == 0:
            self.empty = self.empty or h["path"]
            return
        with open(h["path"], "rb") as src:
            raw = src.read(h["start"])
        if self.first is None:
            self.first = h
            self.header = bytearray(raw)
            self.dst = open(self.out, "wb")  # noqa: SIM115  (closed in close())
            self.dst.write(self.header)
            if h["laz"]:
                self.dst.write(struct.pack("<q", -1))  # the chunk table's offset, patched
        elif h["laz"] and self.last_n % LAZ_CHUNK_POINTS:
            raise ValueError(f"a part of {self.last_n} points is not whole LAZ chunks")
        self.raw.append(raw)
        with open(h["path"], "rb") as src:
            if not self.first["laz"]:
                record = (os.path.getsize(h["path"]) - h["start"]) // max(h["n"], 1)
                _copy_range(src, self.dst, h["start"], h["n"] * record)
            else:
                src.seek(h["start"])
                chunks = lazrs.read_chunk_table(src, h["vlr"])
                src.seek(h["start"])
                (table_at,) = struct.unpack("<q", src.read(8))
                _copy_range(src, self.dst, h["start"] + 8, table_at - h["start"] - 8)
                self.table += [(int(c), int(b)) for c, b in chunks]
        self.last_n = h["n"]
        self.total += h["n"]
        self.mins.append(h["mins"])
        self.maxs.append(h["maxs"])

    def close(self) -> int:
        import lazrs

        if self.first is None:  # no part has a point: the empty part as it is
            if self.empty is None:
                raise ValueError("nothing to join")
            self.out.write_bytes(Path(self.empty).read_bytes())
            return 0
        header, raw, total, dst = self.header, self.raw, self.total, self.dst
        for at, code in _extra_stats_at(raw[0]):  # each extra dimension's min and max
            lo = min(struct.unpack_from("<" + code, r, at)[0] for r in raw)
            hi = max(struct.unpack_from("<" + code, r, at + 24)[0] for r in raw)
            struct.pack_into("<" + code, header, at, lo)
            struct.pack_into("<" + code, header, at + 24, hi)
        mins = np.min(self.mins, axis=0)
        maxs = np.max(self.maxs, axis=0)
        legacy = struct.unpack_from("<I", header, _HDR_LEGACY_COUNT)[0]
        struct.pack_into(
            "<I", header, _HDR_LEGACY_COUNT, total if legacy and total < 1 << 32 else 0
        )
        struct.pack_into("<5I", header, _HDR_LEGACY_COUNT + 4, *([0] * 5))
        struct.pack_into(
            "<6d", header, _HDR_BOUNDS, maxs[0], mins[0], maxs[1], mins[1], maxs[2], mins[2]
        )
        struct.pack_into("<QI", header, _HDR_EVLRS, 0, 0)
        struct.pack_into("<Q", header, _HDR_COUNT, total)
        struct.pack_into("<15Q", header, _HDR_COUNT + 8, *([0] * 15))
        try:
            if self.first["laz"]:
                table_offset = dst.tell()
                lazrs.write_chunk_table(dst, self.table, self.first["vlr"])
                dst.seek(len(header))
                dst.write(struct.pack("<q", table_offset))
            dst.seek(0)
            dst.write(header)
        finally:
            dst.close()
            self.dst = None
        return total

    def abort(self) -> None:
        if self.dst is not None:
            self.dst.close()
            self.dst = None

    def __enter__(self) -> LasJoin:
        return self

    def __exit__(self, exc_type: Any, *exc: object) -> None:
        if exc_type is None:
            self.total = self.close() if self.dst is not None or self.first is None else 0
        else:
            self.abort()

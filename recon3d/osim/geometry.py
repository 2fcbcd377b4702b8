"""Mesh files named by an OpenSim model: found beside the model or in a geometry folder; VTK
PolyData (.vtp, simple XML) converted to STL so the rerun viewer can draw them."""

from __future__ import annotations

import base64
import xml.etree.ElementTree as ET
import zlib
from pathlib import Path

import numpy as np

_DIRECT = (".stl", ".obj", ".ply")
_TYPES = {
    "Float32": "<f4",
    "Float64": "<f8",
    "Int32": "<i4",
    "Int64": "<i8",
    "UInt32": "<u4",
    "UInt64": "<u8",
    "UInt8": "<u1",
    "Int8": "<i1",
}


def find_mesh(name: str, folders: list[Path]) -> Path | None:
    """The first existing ``name`` (or the same stem with a mesh suffix) in ``folders``."""
    stem = Path(name).stem
    for folder in folders:
        for candidate in (folder / name, *(folder / f"{stem}{s}" for s in (".vtp", *_DIRECT))):
            if candidate.is_file():
                return candidate
    return None


def _data_array(el: ET.Element, header: str, compressed: bool) -> np.ndarray:
    dtype = np.dtype(_TYPES[el.get("type", "Float32")])
    text = (el.text or "").strip()
    if el.get("format", "ascii") == "ascii":
        return np.array(text.split(), dtype=float).astype(dtype)
    raw = base64.b64decode(text)
    hdt = np.dtype(_TYPES[header])
    if not compressed:
        n = int(np.frombuffer(raw[: hdt.itemsize], hdt)[0])
        return np.frombuffer(base64.b64decode(text)[hdt.itemsize : hdt.itemsize + n], dtype)
    # Compressed: header [blocks, block size, last size, sizes…], each encoded alone or together.
    first = base64.b64decode(text[: 4 * ((hdt.itemsize + 2) // 3)])[: hdt.itemsize]
    blocks = int(np.frombuffer(first, hdt)[0])
    head_len = (3 + blocks) * hdt.itemsize
    head_b64 = 4 * ((head_len + 2) // 3)
    header_vals = np.frombuffer(base64.b64decode(text[:head_b64])[:head_len], hdt)
    body = base64.b64decode(text[head_b64:])
    out, at = [], 0
    for size in header_vals[3:]:
        out.append(zlib.decompress(body[at : at + int(size)]))
        at += int(size)
    return np.frombuffer(b"".join(out), dtype)


def read_vtp(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (n, 3) and triangles (k, 3) of a VTK PolyData file (polygons fanned to triangles)."""
    root = ET.parse(path).getroot()
    header = root.get("header_type", "UInt32")
    compressed = root.get("compressor") is not None
    piece = root.find("PolyData/Piece")
    if piece is None:
        raise ValueError("no PolyData piece")
    points = _data_array(piece.find("Points/DataArray"), header, compressed).reshape(-1, 3)
    polys = piece.find("Polys")
    arrays = {a.get("Name"): a for a in polys.findall("DataArray")} if polys is not None else {}
    if "connectivity" not in arrays:
        raise ValueError("no polygons")
    conn = _data_array(arrays["connectivity"], header, compressed).astype(int)
    offsets = _data_array(arrays["offsets"], header, compressed).astype(int)
    faces, start = [], 0
    for end in offsets:
        poly = conn[start:end]
        faces.extend((poly[0], poly[i], poly[i + 1]) for i in range(1, len(poly) - 1))
        start = end
    return points.astype(float), np.array(faces, dtype=int).reshape(-1, 3)


def prepare_mesh(source: Path, out_dir: Path) -> Path:
    """A mesh file rerun can draw, in ``out_dir``: STL/OBJ/PLY copied, .vtp converted to STL."""
    import trimesh

    out_dir.mkdir(parents=True, exist_ok=True)
    if source.suffix.lower() in _DIRECT:
        target = out_dir / source.name
        target.write_bytes(source.read_bytes())
        return target
    vertices, faces = read_vtp(source)
    target = out_dir / f"{source.stem}.stl"
    trimesh.Trimesh(vertices, faces, process=False).export(target)
    return target

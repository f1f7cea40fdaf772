"""Bodies an attacker would send (issue 15), at any size: the tests use them small, and
``benchmarks/hostile_clients.py`` at the sizes that hurt a real server.

Every builder returns bytes (or a JSON-ready dict) that is valid enough to get past the
first checks of its format, so that it reaches the code it attacks.
"""

from __future__ import annotations

import json
import struct

import numpy as np

from service.codecs import encode_point_array

__all__ = [
    "lzf_zero_stream",
    "pcd_lzf_bomb",
    "ply_list_before_vertex",
    "ply_ascii_rows",
    "pcd_ascii_rows",
    "ply_more_vertices_than_declared",
    "npy_negative_shape",
    "json_unknown_keys",
    "json_deep_nesting",
    "scattered_cloud",
    "small_request",
]

# LZF: a control byte >= 0x20 is a back-reference; 0xE0 0xFF 0x00 copies 7 + 255 + 2 =
# 264 bytes from one byte back, the longest run a 3-byte token can produce.
_LZF_LONGEST = b"\xe0\xff\x00"


def lzf_zero_stream(size: int) -> bytes:
    """An LZF block that decompresses to ``size`` zero bytes (about 88x smaller)."""
    if size < 1:
        return b""
    out = [b"\x00\x00"]  # a 1-byte literal run: one zero byte
    left = size - 1
    full, rest = divmod(left, 264)
    out.append(_LZF_LONGEST * full)
    if rest >= 9:
        out.append(bytes([0xE0, rest - 9, 0x00]))
    elif rest >= 3:
        out.append(bytes([((rest - 2) << 5), 0x00]))
    elif rest:
        out.append(bytes([rest - 1]) + b"\x00" * rest)
    return b"".join(out)


def pcd_lzf_bomb(points: int) -> bytes:
    """A binary_compressed PCD whose header claims ``points`` xyz points and whose LZF
    block really decompresses to all of them (12 bytes a point)."""
    usize = points * 12
    block = lzf_zero_stream(usize)
    header = (
        f"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {points}\n"
        f"HEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {points}\nDATA binary_compressed\n"
    ).encode()
    return header + struct.pack("<II", len(block), usize) + block


def ply_list_before_vertex(rows: int, text: bool = False, vertices: int = 3) -> bytes:
    """A PLY whose ``face`` element (``rows`` rows of an empty list) comes before
    ``vertex``: the layout that sends plyfile down its per-row Python reader."""
    header = (
        "ply\nformat {} 1.0\nelement face {}\nproperty list uchar int vertex_indices\n"
        "element vertex {}\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    )
    if text:
        head = header.format("ascii", rows, vertices).encode()
        verts = b"".join(f"{i} {i + 1} {i + 2}\n".encode() for i in range(vertices))
        return head + b"0\n" * rows + verts
    head = header.format("binary_little_endian", rows, vertices).encode()
    verts = np.arange(vertices * 3, dtype="<f4").tobytes()
    return head + b"\x00" * rows + verts


def ply_ascii_rows(rows: int) -> bytes:
    """An ascii PLY of ``rows`` vertices (6 bytes a row)."""
    head = (
        f"ply\nformat ascii 1.0\nelement vertex {rows}\nproperty float x\nproperty float y\n"
        "property float z\nend_header\n"
    ).encode()
    return head + b"0 0 0\n" * rows


def pcd_ascii_rows(rows: int) -> bytes:
    """An ascii PCD of ``rows`` points (6 bytes a row)."""
    head = (
        f"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {rows}\nHEIGHT 1\n"
        f"POINTS {rows}\nDATA ascii\n"
    ).encode()
    return head + b"0 0 0\n" * rows


def ply_more_vertices_than_declared(declared: int, present: int, text: bool = False) -> bytes:
    """A PLY whose body holds ``present`` vertices but whose header declares ``declared``."""
    pts = np.arange(present * 3, dtype="<f4").reshape(present, 3)
    fmt = "ascii" if text else "binary_little_endian"
    head = (
        f"ply\nformat {fmt} 1.0\nelement vertex {declared}\nproperty float x\nproperty float y\n"
        "property float z\nend_header\n"
    ).encode()
    if text:
        return head + b"".join(f"{a:g} {b:g} {c:g}\n".encode() for a, b, c in pts)
    return head + pts.tobytes()


def npy_negative_shape(rows: int = -1) -> bytes:
    """An NPY header declaring shape (rows, 3) with a negative row count, and 12 bytes."""
    header = {"descr": "<f4", "fortran_order": False, "shape": (rows, 3)}
    text = repr(header).encode("latin1")
    pad = 64 - (10 + len(text) + 1) % 64
    text += b" " * pad + b"\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(text)) + text + b"\x00" * 12


def small_request(n: int = 200, seed: int = 0) -> dict:
    """A valid /register JSON body of two small clouds."""
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-2, 2, (n, 3)).astype(np.float32)
    return {"source": encode_point_array(pts), "target": encode_point_array(pts)}


def json_unknown_keys(keys: int, base: dict | None = None) -> bytes:
    """A /register body with ``keys`` unknown top-level keys (about 12 bytes each)."""
    head = json.dumps(base if base is not None else small_request()).encode()
    extra = b",".join(b'"k%d":0' % i for i in range(keys))
    return head[:-1] + (b"," + extra if keys else b"") + b"}"


def json_deep_nesting(depth: int) -> bytes:
    """``{"source": [[[[...]]]]}``: arrays nested ``depth`` deep."""
    return b'{"source":' + b"[" * depth + b"]" * depth + b"}"


def scattered_cloud(n: int, half_width: float = 1e5, seed: int = 0) -> np.ndarray:
    """``n`` points uniform in a cube of +-``half_width`` m: nothing shrinks under
    voxelisation, so every later stage sees all of them."""
    rng = np.random.default_rng(seed)
    return rng.uniform(-half_width, half_width, (n, 3)).astype(np.float32)

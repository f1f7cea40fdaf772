"""NPY: the header through numpy.lib.format, the data viewed after checking its size.

Headers are parsed one at a time (``_HEADER_LOCK``): numpy reads them with
``ast.literal_eval``, and CPython 3.11's AST constructor keeps its recursion depth in
state shared by all threads, so two threads parsing at once can fail with
``SystemError: AST constructor recursion depth mismatch`` (CPython gh-106905). The client
reads the clouds of pairs in flight in worker threads, and so does the service.
"""

from __future__ import annotations

import io
import threading

import numpy as np

from .detect import MAX_HEADER_BYTES, wrong_format_hint
from .errors import PointCloudFormatError, format_error
from .fields import XYZ, xyz_from_fields
from .limits import NO_LIMITS, CloudHeader, ReadLimits

__all__ = ["read_npy", "probe_npy"]

#: one NPY header parse at a time in the process (see the module docstring)
_HEADER_LOCK = threading.Lock()


def _plan(view: memoryview, limits: ReadLimits) -> tuple[tuple, bool, np.dtype, int]:
    """(shape, fortran order, dtype, data offset), checked against the body and the limits."""
    prefix = bytes(view[:MAX_HEADER_BYTES])
    if not prefix.startswith(b"\x93NUMPY"):
        pickled = prefix[:1] == b"\x80"
        raise format_error(
            "npy",
            "not an NPY file (no \\x93NUMPY signature)"
            + ("; it looks like a Python pickle, which is never loaded" if pickled else "")
            + wrong_format_hint(view, "npy"),
        )
    stream = io.BytesIO(prefix)
    fmt_lib = np.lib.format
    try:
        version = fmt_lib.read_magic(stream)
        if version == (1, 0):
            with _HEADER_LOCK:
                shape, fortran, dtype = fmt_lib.read_array_header_1_0(stream)
        elif version in ((2, 0), (3, 0)):
            # 3.0 differs from 2.0 only in allowing UTF-8 field names, which an
            # (n, 3) array has none of; latin-1 decoding reads its header the same.
            with _HEADER_LOCK:
                shape, fortran, dtype = fmt_lib.read_array_header_2_0(stream)
        else:
            raise format_error("npy", f"unsupported NPY version {version[0]}.{version[1]}")
    except PointCloudFormatError:
        raise
    except (ValueError, SyntaxError, EOFError) as exc:
        raise format_error("npy", f"bad header: {exc}") from None
    body = stream.tell()

    if dtype.hasobject:
        raise format_error(
            "npy",
            "the array holds Python objects, which would need unpickling; "
            "refused (as np.load(allow_pickle=False) does). Save a numeric (n, 3) array.",
        )
    if dtype.names is not None:
        if len(shape) != 1 or any(a not in dtype.names for a in XYZ):
            raise format_error(
                "npy",
                f"structured array {dtype} of shape {shape}: expected a 1-D "
                "array with fields x, y, z, or a numeric (n, 3) array",
            )
        kinds = {dtype.fields[a][0].kind for a in XYZ}
    else:
        if len(shape) != 2 or shape[1] < 3:
            raise format_error(
                "npy",
                f"array of shape {shape}: expected (n, 3), or (n, k) with k >= 3 whose first three columns are x, y, z",
            )
        kinds = {dtype.kind}
    if not kinds <= {"f", "i", "u"}:
        raise format_error("npy", f"dtype {dtype} is not an integer or floating-point type")
    if any(int(d) < 0 for d in shape):
        raise format_error("npy", f"bad header: shape {shape} has a negative dimension")
    limits.check_points("npy", int(shape[0]))

    count = int(np.prod(shape, dtype=np.int64)) if shape else 1
    need = count * dtype.itemsize
    if need > len(view) - body:
        raise format_error(
            "npy",
            f"truncated: shape {shape} of {dtype} needs {need} bytes, but only {len(view) - body} follow the header",
        )
    if need < len(view) - body:
        raise format_error(
            "npy",
            f"the file holds {len(view) - body - need} bytes after the {shape} array "
            "its header declares; fix the header's shape",
        )
    return shape, fortran, dtype, body


def _decode_bytes(shape: tuple, fortran: bool, dtype: np.dtype) -> int:
    # a Fortran-order array is copied once into C order on the way to float32
    return int(np.prod(shape, dtype=np.int64)) * dtype.itemsize if fortran else 0


def probe_npy(view: memoryview) -> CloudHeader:
    """The row count and decode size the header declares (checked against the body)."""
    shape, fortran, dtype, _ = _plan(view, NO_LIMITS)
    return CloudHeader("npy", int(shape[0]), _decode_bytes(shape, fortran, dtype))


def read_npy(view: memoryview, limits: ReadLimits = NO_LIMITS) -> np.ndarray:
    shape, fortran, dtype, body = _plan(view, limits)
    limits.check(CloudHeader("npy", int(shape[0]), _decode_bytes(shape, fortran, dtype)), "the array")
    count = int(np.prod(shape, dtype=np.int64)) if shape else 1
    flat = np.frombuffer(view, dtype=dtype, count=count, offset=body)
    if dtype.names is not None:
        return xyz_from_fields(flat)
    arr = flat.reshape(shape[::-1]).T if fortran else flat.reshape(shape)
    return np.array(arr[:, :3], dtype=np.float32, order="C")  # always a fresh copy

"""What goes over the wire for the HTTP client: request bodies and answers parsed.

Shared by ``Client`` and ``AsyncClient`` (``service.client``): building the JSON body of
a registration (with the re-centring of far-away pairs), and turning the service's
answers, good or bad, into ``RegistrationResponse`` or the ``client_errors`` tree.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any, Iterable, Mapping, Sequence

import httpx
import numpy as np

from model.registration.information import PoseInformation, in_source_frame

from .client_errors import AuthenticationError, EquiGSPRError, OverloadedError, RequestError, ServerError
from .client_points import PointsLike, encode_points, load_points64, shared_offset, uncentre
from .client_response import RegistrationResponse

__all__ = [
    "Encoding",
    "register_body",
    "pair_bodies",
    "moved_back",
    "batch_moved_back",
    "dumps",
    "read_body",
    "error_from_response",
    "ok_json",
    "parse_register",
    "parse_batch",
]


@dataclass(frozen=True)
class Encoding:
    dtype: str
    compression: str


def register_body(
    source: PointsLike,
    target: PointsLike,
    profile: str,
    refine: bool,
    solver: str | None,
    source_origin: Any,
    target_origin: Any,
    enc: Encoding,
    guess: Mapping[str, Any] | None = None,
) -> tuple[dict[str, Any], np.ndarray | None]:
    """The JSON body of one registration, and the shift applied to both clouds (None: none).

    A pair far from the origin (map or survey coordinates, ``shared_offset``) is moved
    near it in float64 before the clouds are narrowed to float32; the caller maps the
    answer back with ``uncentre``. ``guess``: ``initial_guess`` (moved with the clouds),
    ``max_deviation_deg``, ``max_deviation_m``, ``global_search``; None values are left out.
    """
    src, tgt = load_points64(source), load_points64(target)
    offset = shared_offset(src, tgt)
    drop = True
    if offset is not None:
        # drop invalid rows before the shift moves (0, 0, 0) "no return" rows off zero
        src, tgt = (_valid_rows(a) - offset for a in (src, tgt))
        source_origin, target_origin = (
            None if o is None else np.asarray(o, np.float64) - offset for o in (source_origin, target_origin)
        )
        drop = False
    body: dict[str, Any] = {
        "source": encode_points(
            src,
            dtype=enc.dtype,
            compression=enc.compression,
            origin=source_origin,  # type: ignore[arg-type]
            drop_invalid=drop,
        ),
        "target": encode_points(
            tgt,
            dtype=enc.dtype,
            compression=enc.compression,
            origin=target_origin,  # type: ignore[arg-type]
            drop_invalid=drop,
        ),
        "profile": profile,
        "refine": bool(refine),
    }
    if solver is not None:  # omitted rather than null: the service picks its default
        body["solver"] = solver
    for name, value in (guess or {}).items():
        if value is None or (name == "global_search" and not value):
            continue
        if name == "initial_guess":
            value = centre(value, offset)
        body[name] = value
    return body, offset


def centre(T: Any, offset: np.ndarray | None) -> Any:
    """A caller-frame pose (nested lists) between the clouds once both are shifted by
    ``-offset`` (``uncentre``'s inverse); a malformed one goes as it is, for the service to
    name the field."""
    try:
        M = np.array(T, dtype=np.float64)
    except (TypeError, ValueError):
        return T
    if offset is not None and M.shape == (4, 4):
        c = np.asarray(offset, np.float64)
        M[:3, 3] = M[:3, 3] - c + M[:3, :3] @ c
    return M.tolist()


#: the request fields of an initial guess, as ``register()`` and a batch item name them
GUESS_FIELDS = ("initial_guess", "max_deviation_deg", "max_deviation_m", "global_search")


def _valid_rows(points: np.ndarray) -> np.ndarray:
    keep = np.isfinite(points).all(axis=1) & (points != 0).any(axis=1)
    return points if keep.all() else points[keep]


def _pair_body(
    item: Any, profile: str, refine: bool, solver: str | None, enc: Encoding
) -> tuple[dict[str, Any], np.ndarray | None]:
    """One pair of ``register_batch``: (source, target) or a dict with register()'s names."""
    if isinstance(item, Mapping):
        return register_body(
            item["source"],
            item["target"],
            item.get("profile", profile),
            item.get("refine", refine),
            item.get("solver", solver),
            item.get("source_origin"),
            item.get("target_origin"),
            enc,
            {k: item.get(k) for k in GUESS_FIELDS},
        )
    src, tgt = item
    return register_body(src, tgt, profile, refine, solver, None, None, enc)


def pair_bodies(
    pairs: Iterable[Any], profile: str, refine: bool, solver: str | None, enc: Encoding
) -> tuple[list[dict[str, Any]], list[np.ndarray | None]]:
    built = [_pair_body(p, profile, refine, solver, enc) for p in pairs]
    return [b for b, _ in built], [o for _, o in built]


def moved_back(res: RegistrationResponse, offset: np.ndarray | None) -> RegistrationResponse:
    """``res`` with its pose in the caller's frames (see ``register_body``)."""
    if offset is not None:
        res.T_target_source = uncentre(res.T_target_source, offset)
        res.translation = res.T_target_source[:3, 3].copy()
        if res.information is not None:  # the tangent is the source frame's: it moved too
            moved = in_source_frame(PoseInformation(res.information, res.covariance, float("nan"), 0), offset)
            res.information, res.covariance = moved.information, moved.covariance
    return res


def dumps(body: Any) -> bytes:
    # serialised once, so a retry re-sends the same bytes without re-encoding the clouds
    return json.dumps(body, separators=(",", ":"), allow_nan=False).encode("utf-8")


def _error_fields(body: Any, fallback: str) -> tuple[str | None, str, str | None]:
    """(code, message, field) from the contract's {"error": {...}} (or FastAPI's {"detail"})."""
    if isinstance(body, Mapping):
        err = body.get("error")
        if isinstance(err, Mapping):
            return err.get("code"), str(err.get("message") or fallback), err.get("field")
        if "detail" in body:  # a route the service did not wrap (404, 405, a validator)
            return None, str(body["detail"]), None
    if isinstance(body, str) and body.strip():
        return None, body.strip()[:300], None
    return None, fallback, None


def read_body(resp: httpx.Response) -> Any:
    try:
        return resp.json()
    except (ValueError, UnicodeDecodeError):
        return resp.text


def error_from_response(
    resp: httpx.Response, attempts: int, request_id: str | None, retry_after: float | None = None
) -> EquiGSPRError:
    status = resp.status_code
    body = read_body(resp)
    code, message, fld = _error_fields(body, f"HTTP {status} {resp.reason_phrase}".strip())
    kw = dict(
        status=status,
        code=code or f"http_{status}",
        field=fld,
        attempts=attempts,
        request_id=resp.headers.get("x-request-id") or request_id,
        body=body,
    )
    if status in (401, 403):
        return AuthenticationError(message, **kw)
    if status == 503:
        return OverloadedError(message, retry_after=retry_after, **kw)
    if 400 <= status < 500:
        return RequestError(message, **kw)
    return ServerError(message, **kw)


def ok_json(resp: httpx.Response, attempts: int, request_id: str | None) -> Any:
    try:
        return resp.json()
    except (ValueError, UnicodeDecodeError):
        raise ServerError(
            f"the service answered {resp.status_code} with a body that is not JSON",
            status=resp.status_code,
            code="bad_response",
            attempts=attempts,
            request_id=request_id,
            body=resp.text[:300],
        ) from None


def parse_register(resp: httpx.Response, attempts: int, request_id: str | None) -> RegistrationResponse:
    body = ok_json(resp, attempts, request_id)
    rid = resp.headers.get("x-request-id") or request_id
    try:
        return RegistrationResponse.from_json(body, request_id=rid, attempts=attempts)
    except (ValueError, TypeError) as exc:
        raise ServerError(
            f"malformed registration response: {exc}",
            status=resp.status_code,
            code="bad_response",
            attempts=attempts,
            request_id=rid,
            body=body,
        ) from None


def parse_batch(
    resp: httpx.Response, attempts: int, request_id: str | None, n: int
) -> list[RegistrationResponse | EquiGSPRError]:
    """Results of /register/batch in request order: a response per pair, or the pair's
    error as an exception *instance* (not raised), so one bad pair loses no others.
    Accepts ``{"results": [...]}`` (also "responses" / "pairs") or a bare list."""
    body = ok_json(resp, attempts, request_id)
    rid = resp.headers.get("x-request-id") or request_id
    items = body
    if isinstance(body, Mapping):
        items = next((body[k] for k in ("results", "responses", "pairs") if isinstance(body.get(k), list)), None)
    if not isinstance(items, list) or len(items) != n:
        raise ServerError(
            f"malformed batch response: expected a list of {n} results",
            status=resp.status_code,
            code="bad_response",
            attempts=attempts,
            request_id=rid,
            body=body,
        )
    out: list[RegistrationResponse | EquiGSPRError] = []
    for k, item in enumerate(items):
        # the service's items are {"status": 200, "result": {...}} or {"status": 4xx, "error": {...}}
        if isinstance(item, Mapping) and isinstance(item.get("result"), Mapping):
            item = item["result"]
        elif isinstance(item, Mapping) and item.get("error") is not None:
            err = item["error"] if isinstance(item["error"], Mapping) else {"message": str(item["error"])}
            status = item.get("status") or err.get("status")
            cls = ServerError if isinstance(status, int) and status >= 500 else RequestError
            out.append(
                cls(
                    str(err.get("message") or "pair failed"),
                    status=status,
                    code=err.get("code"),
                    field=err.get("field"),
                    attempts=attempts,
                    request_id=rid,
                    body=item,
                )
            )
            continue
        try:
            out.append(RegistrationResponse.from_json(item, request_id=rid, attempts=attempts))
        except (ValueError, TypeError) as exc:
            out.append(
                ServerError(
                    f"malformed result {k}: {exc}",
                    status=resp.status_code,
                    code="bad_response",
                    attempts=attempts,
                    request_id=rid,
                    body=item,
                )
            )
    return out


def batch_moved_back(
    results: list[RegistrationResponse | EquiGSPRError], offsets: Sequence[np.ndarray | None]
) -> list[RegistrationResponse | EquiGSPRError]:
    return [r if isinstance(r, EquiGSPRError) else moved_back(r, o) for r, o in zip(results, offsets)]

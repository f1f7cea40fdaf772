#!/usr/bin/env python3
"""Regenerate the example outputs of docs/client.md from real runs.

Each example in docs/client.md sits between ``<!-- example: NAME -->`` and
``<!-- /example -->``; this script runs the example's command on the dev data
(``../shared/data``) with the shipped models, a service it starts itself on a free
loopback port (shown as 127.0.0.1:8000), and writes the command and its stdout (the
progress bars go to stderr) back between the markers, with the commit it ran at::

    .venv/bin/python docs/client_examples.py            # rewrite docs/client.md
    .venv/bin/python docs/client_examples.py --check    # exit 1 if an example's command changed

tests/service/test_client_docs.py checks that the document's examples are exactly this
script's, and that the numbers in them are the shipped models'.
"""

from __future__ import annotations

import argparse
import os
import re
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DOC = REPO / "docs" / "client.md"
DATA = REPO.parent / "shared" / "data"
SHOWN_URL = "http://127.0.0.1:8000"
EQUIGSPR = ".venv/bin/equigspr"
KITTI_STAMP_0 = 1_317_384_000.0  # a stamp of the KITTI recording day (2011-09-30); scans 0.1 s apart

PYTHON_EXAMPLE = f'''from service.client import Client

with Client("{SHOWN_URL}") as c:
    r = c.register("data/3dmatch-redkitchen/cloud_bin_1.ply", "data/3dmatch-redkitchen/cloud_bin_0.ply",
                   profile="indoor")
print(r)'''


@dataclass(frozen=True)
class Example:
    """One example: ``shown`` is what the document prints as the command; ``argv`` runs it
    (in the scratch folder, where ``data`` links to ../shared/data)."""

    name: str
    shown: str
    argv: list[str]
    lang: str = "console"


def examples() -> list[Example]:
    eq = [str(REPO / EQUIGSPR)]
    url = ["--url", SHOWN_URL]
    return [
        Example("python", PYTHON_EXAMPLE, [str(REPO / ".venv/bin/python"), "-c", PYTHON_EXAMPLE], lang="python"),
        Example(
            "register",
            f"{EQUIGSPR} register data/3dmatch-redkitchen/cloud_bin_1.ply "
            "data/3dmatch-redkitchen/cloud_bin_0.ply --plot overlay.png",
            eq
            + [
                "register",
                "data/3dmatch-redkitchen/cloud_bin_1.ply",
                "data/3dmatch-redkitchen/cloud_bin_0.ply",
                "--plot",
                "overlay.png",
            ],
        ),
        Example("manifest", "cat pairs.csv", ["cat", "pairs.csv"]),
        Example(
            "batch",
            f"{EQUIGSPR} batch pairs.csv --url {SHOWN_URL} --concurrency 4 --out results.jsonl",
            eq + ["batch", "pairs.csv", *url, "--concurrency", "4", "--out", "results.jsonl", "--no-progress"],
        ),
        Example(
            "batch-again",
            f'{EQUIGSPR} batch pairs.csv --url {SHOWN_URL} --out results.jsonl; echo "exit $?"',
            [
                "sh",
                "-c",
                f'{eq[0]} batch pairs.csv --url {SHOWN_URL} --out results.jsonl --no-progress; echo "exit $?"',
            ],
        ),
        Example(
            "odometry",
            f"{EQUIGSPR} odometry data/kitti-00 --url {SHOWN_URL} --out poses.txt --plot trajectory.png",
            eq + ["odometry", "data/kitti-00", *url, "--out", "poses.txt", "--plot", "trajectory.png"],
        ),
        Example(
            "odometry-bag",
            f"{EQUIGSPR} odometry kitti_bag --topic /velodyne_points --stride 1 --url {SHOWN_URL} --out bag_poses.txt",
            eq
            + ["odometry", "kitti_bag", "--topic", "/velodyne_points", "--stride", "1", *url, "--out", "bag_poses.txt"],
        ),
        Example("tum", "head -2 bag_poses.tum", ["head", "-2", "bag_poses.tum"]),
    ]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _prepare(scratch: Path) -> None:
    """data -> ../shared/data, a manifest of the dev pairs, a ROS 2 bag of the KITTI scans."""
    sys.path.insert(0, str(REPO))
    import json

    from model.geometry.pointio import read_points
    from service.client_bags import write_bag

    (scratch / "data").symlink_to(DATA)
    pairs = json.loads((DATA / "pairs.json").read_text())
    rows = [f"data/{p['source']},data/{p['target']},{p['profile']},{p['id']}" for p in pairs]
    rows.append("data/kitti-00/000009.bin,data/kitti-00/000005.bin,outdoor,outdoor-9-5")  # a scan that is not there
    (scratch / "pairs.csv").write_text("source,target,profile,id\n" + "\n".join(rows) + "\n")
    scans = sorted((DATA / "kitti-00").glob("*.bin"))
    write_bag(
        scratch / "kitti_bag",
        [read_points(s) for s in scans],
        [KITTI_STAMP_0 + 0.1 * int(s.stem) for s in scans],
        topic="/velodyne_points",
        storage="mcap",
    )


def _serve(port: int) -> subprocess.Popen:
    env = {**os.environ, "EQUIGSPR_LOG_LEVEL": "WARNING"}
    proc = subprocess.Popen(
        [str(REPO / EQUIGSPR), "serve", "--port", str(port)],
        cwd=REPO,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/readyz", timeout=1) as r:
                if r.status == 200:
                    return proc
        except OSError:
            time.sleep(0.2)
    proc.terminate()
    raise RuntimeError("the service did not become ready")


def run_all() -> tuple[dict[str, str], float]:
    """name -> the text between the example's markers, and the machine's highest 1-minute
    load average while they ran (the times in them are slower on a shared machine)."""
    load = os.getloadavg()[0]
    port = _free_port()
    real_url = f"http://127.0.0.1:{port}"
    out: dict[str, str] = {}
    with tempfile.TemporaryDirectory(prefix="equigspr-doc-") as tmp:
        scratch = Path(tmp)
        _prepare(scratch)
        proc = _serve(port)
        try:
            for ex in examples():
                argv = [a.replace(SHOWN_URL, real_url) for a in ex.argv]
                r = subprocess.run(
                    argv,
                    cwd=scratch,
                    capture_output=True,
                    text=True,
                    timeout=600,
                    env={**os.environ, "PYTHONPATH": str(REPO)},
                )
                text = r.stdout.replace(real_url, SHOWN_URL).replace(str(scratch) + "/", "").rstrip()
                if r.returncode not in (0, 1) or (not ex.name.startswith("batch") and r.returncode):
                    raise RuntimeError(f"{ex.name}: exit {r.returncode}\n{r.stdout}\n{r.stderr}")
                if ex.lang == "python":
                    printed = "\n".join("# " + line for line in text.splitlines())
                    out[ex.name] = f"```python\n{ex.shown}\n{printed}\n```"
                else:
                    out[ex.name] = f"```console\n$ {ex.shown}\n{text}\n```"
                print(f"ran {ex.name}", file=sys.stderr)
                load = max(load, os.getloadavg()[0])
        finally:
            proc.terminate()
            proc.wait(30)
    return out, load


_BLOCK = re.compile(r"(<!-- example: (?P<name>[\w-]+) -->\n)(?P<body>.*?)(\n<!-- /example -->)", re.S)


def blocks(text: str) -> dict[str, str]:
    """name -> body of each example block of a document."""
    return {m["name"]: m["body"] for m in _BLOCK.finditer(text)}


def shown_command(body: str) -> str:
    """The command an example block shows (its ``$ `` line, or the Python snippet)."""
    if body.startswith("```python"):
        return body.split("\n", 1)[1].rsplit("\n# ", 1)[0]
    return body.split("\n", 2)[1].removeprefix("$ ")


def rewrite(text: str, new: dict[str, str], commit: str, load: float) -> str:
    missing = set(new) - set(blocks(text))
    if missing:
        raise SystemExit(f"docs/client.md has no marker for {sorted(missing)}")
    text = _BLOCK.sub(lambda m: m.group(1) + new.get(m["name"], m["body"]) + m.group(4), text)
    text = re.sub(r"<!-- examples-load: .*? -->", f"<!-- examples-load: {load:.1f} -->", text)
    return re.sub(r"<!-- examples-made-at: .*? -->", f"<!-- examples-made-at: {commit} -->", text)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true", help="only check that the document shows this script's commands")
    ap.add_argument(
        "--commit",
        help="the commit the code is at, for a tree that is not a git checkout "
        "(an exported snapshot); default: git rev-parse HEAD",
    )
    args = ap.parse_args()
    text = DOC.read_text()
    if args.check:
        have = {k: shown_command(v) for k, v in blocks(text).items()}
        want = {e.name: e.shown for e in examples()}
        if have != want:
            print(f"docs/client.md examples differ from the script's: {sorted(set(have) ^ set(want)) or 'commands'}")
            return 1
        return 0
    commit = (
        args.commit
        or subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True
        ).stdout.strip()
        or "unknown"
    )
    examples_out, load = run_all()
    DOC.write_text(rewrite(text, examples_out, commit, load))
    print(f"wrote {DOC.relative_to(REPO)}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

#!/bin/sh
# Build the service's runtime Python environment. The Dockerfile's builder stage RUNs this
# script, and tests/deploy/test_image_env.py runs the same RUN lines on a machine without a
# Docker engine, so what the test checks is what the image gets.
#
#   install-runtime.sh VENV VARIANT SRC [PHASE]
#     VENV     virtual environment to create or fill (/opt/venv in the image)
#     VARIANT  cpu  -> requirements/serve.txt       (onnxruntime)
#              cuda -> requirements/serve-cuda.txt  (onnxruntime-gpu, never beside onnxruntime)
#     SRC      project sources: pyproject.toml, README.md, model/, export/, service/, requirements/
#     PHASE    deps     create VENV, install the locked requirements (a Docker layer that
#                       survives code changes)
#              project  pip install --no-deps SRC, then check the environment
#              all      both (default)
#   PYTHON     interpreter that creates VENV (default: python3.11)
#
# Both installs use --no-deps: the lock file is the whole environment, and `pip check`
# fails the build if it is not consistent. The checks refuse torch (and the rest of the
# train extra), the wrong onnxruntime distribution and a build without the shipped models.
set -eu

if [ "$#" -lt 3 ]; then
    echo "usage: $0 VENV VARIANT SRC [deps|project|all]" >&2
    exit 2
fi
venv=$1
variant=$2
src=$3
phase=${4:-all}
python=${PYTHON:-python3.11}

case "$variant" in
    cpu) requirements="$src/requirements/serve.txt" ;;
    cuda) requirements="$src/requirements/serve-cuda.txt" ;;
    *) echo "install-runtime.sh: VARIANT must be cpu or cuda, not '$variant'" >&2; exit 2 ;;
esac
case "$phase" in
    deps|project|all) ;;
    *) echo "install-runtime.sh: PHASE must be deps, project or all, not '$phase'" >&2; exit 2 ;;
esac

pip() {
    "$venv/bin/python" -m pip --disable-pip-version-check --no-input "$@"
}

if [ "$phase" != project ]; then
    if [ ! -x "$venv/bin/python" ]; then
        "$python" -m venv "$venv"
    fi
    # wheels only: the runtime base images have no compiler, and a wheel is what was locked
    pip install --no-deps --only-binary=:all: -r "$requirements"
fi

if [ "$phase" != deps ]; then
    pip install --no-deps "$src"
    pip check
    # -I: isolated mode, so that `service` is imported from the venv, not from SRC (the cwd)
    "$venv/bin/python" -I - "$variant" "$requirements" <<'EOF'
"""Refuse an environment that is not the serving one."""
import importlib.metadata as md
import importlib.resources
import importlib.util
import re
import os
import sys

variant, requirements = sys.argv[1], os.path.abspath(sys.argv[2])
if sys.path and sys.path[0] in ("", os.getcwd()):
    sys.path.pop(0)


def canonical(name):
    return re.sub(r"[-_.]+", "-", name).lower()


errors = []
# 1. nothing of training: service/ never imports torch, and the image does not hold it
for module in ("torch", "onnx", "onnxscript", "tqdm", "matplotlib"):
    if importlib.util.find_spec(module) is not None:
        errors.append(f"{module} is importable; the serving image must not hold the train extra")
# 2. exactly the locked distributions (plus the project and the venv's own tooling)
locked = {}
for line in open(requirements, encoding="utf-8"):
    line = line.split("#", 1)[0].strip()
    if line:
        name, _, version = line.partition("==")
        locked[canonical(name)] = version
installed = {canonical(d.metadata["Name"]): d.version for d in md.distributions()}
tooling = {"pip", "setuptools", "wheel", "equigspr"}
for name, version in sorted(installed.items()):
    if name not in tooling and locked.get(name) != version:
        errors.append(f"{name}=={version} is installed but not locked in {requirements}")
for name, version in sorted(locked.items()):
    if installed.get(name) != version:
        errors.append(f"{name}=={version} is locked but {installed.get(name, 'not installed')}")
# 3. one onnxruntime: the GPU build alone in the CUDA image, the CPU build alone otherwise
want, unwanted = ("onnxruntime-gpu", "onnxruntime") if variant == "cuda" else ("onnxruntime", "onnxruntime-gpu")
if want not in installed:
    errors.append(f"{want} is not installed")
if unwanted in installed:
    errors.append(f"{unwanted} is installed beside {want}")
# 4. the shipped models are package data of the installed service package
models = importlib.resources.files("service").joinpath("models")
for name in ("indoor.onnx", "outdoor.onnx"):
    if not models.joinpath(name).is_file():
        errors.append(f"service/models/{name} is missing from the installed package: declare it as "
                      "package data in pyproject.toml ([tool.setuptools.package-data] "
                      'service = ["models/*.onnx"])')
if errors:
    print("install-runtime.sh: the environment is not the serving one:", *errors, sep="\n  ", file=sys.stderr)
    sys.exit(1)
# 5. the app and the console script import with this environment alone (no GPU needed here)
import onnxruntime  # noqa: E402

import service.app  # noqa: E402,F401
import service.cli  # noqa: E402,F401

if "torch" in sys.modules:
    sys.exit("install-runtime.sh: importing service.app imported torch")
print(f"install-runtime.sh: {variant} environment ok: onnxruntime {onnxruntime.__version__}, "
      f"providers {onnxruntime.get_available_providers()}, {len(installed)} distributions")
EOF
fi

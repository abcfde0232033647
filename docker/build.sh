#!/usr/bin/env bash
# Build the qspm image (every service, the router and the simulated device run from it).
#   docker/build.sh            prints the image tag on stdout (qspm:<content hash>, also qspm:latest)
# Offline by design: the base image comes from docker/base-image.sh (debootstrap), the
# project and its dependencies from a wheelhouse built here on the host (pip wheel), so the
# image build itself needs no network. Cached: an image whose tag (a hash of the project's
# files and of docker/) exists is not rebuilt; the wheelhouse is kept in .cache/wheelhouse.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
"$root/tools/venv.sh" >&2
py="$root/.venv/bin/python"
base="${QSPM_BASE_IMAGE:-qspm-base:bookworm}"
"$root/docker/base-image.sh" >&2

if ! "$py" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))'; then
  echo "docker/build.sh: the wheelhouse must be built by Python 3.11 (the base image's); $py is $("$py" -V)" >&2
  exit 2
fi

# The image's content: the packaged code and docker/ (tracked or new files, as git sees the work tree).
files="$(git ls-files -co --exclude-standard -- pyproject.toml README.md qspm planner drivers motion services schemas docker | sort)"
hash="$( (echo "$base"; docker image inspect -f '{{.Id}}' "$base"; echo "$files" | xargs sha256sum) | sha256sum | cut -c1-12)"
tag="qspm:$hash"
if docker image inspect "$tag" >/dev/null 2>&1; then
  echo "image $tag: present" >&2
  docker tag "$tag" qspm:latest
  echo "$tag"
  exit 0
fi

ctx="$(mktemp -d "${TMPDIR:-/tmp}/qspm-image.XXXXXX")"
trap 'rm -rf "$ctx"' EXIT
mkdir -p "$ctx/src" "$ctx/wheelhouse" "$root/.cache/wheelhouse"
echo "$files" | tar -C "$root" -cf - -T - | tar -C "$ctx/src" -xf -   # a clean tree: no stale build/ files
wheels="$root/.cache/wheelhouse"
rm -f "$wheels"/qspm-*.whl
echo "docker/build.sh: wheelhouse (offline first, then the package registry)" >&2
"$py" -m pip wheel --quiet --no-index --find-links "$wheels" -w "$wheels" "$ctx/src" 2>/dev/null \
  || PYTHONWARNINGS=ignore "$py" -m pip wheel --quiet --find-links "$wheels" -w "$wheels" "$ctx/src"
# The dependencies' image, cached by a hash of their wheels.
mkdir -p "$ctx/deps/wheelhouse"
for w in "$wheels"/*.whl; do case "$(basename "$w")" in qspm-*) ;; *) cp "$w" "$ctx/deps/wheelhouse/" ;; esac; done
deps_tag="qspm-deps:$( (docker image inspect -f '{{.Id}}' "$base"; cat "$root/docker/Dockerfile.deps"; ls "$ctx/deps/wheelhouse") | sha256sum | cut -c1-12)"
if ! docker image inspect "$deps_tag" >/dev/null 2>&1; then
  echo "docker/build.sh: building $deps_tag (the dependencies' environment)" >&2
  cp "$root/docker/Dockerfile.deps" "$ctx/deps/Dockerfile"
  docker build --quiet --build-arg "BASE_IMAGE=$base" -t "$deps_tag" "$ctx/deps" >/dev/null
fi
cp "$wheels"/qspm-*.whl "$ctx/wheelhouse/"
cp "$root/docker/Dockerfile" "$ctx/Dockerfile"
# The A3 grid and its time fields, built (or found) on the host for the default geometry:
# the image build then only checks them (they are keyed by the geometry's hash).
mkdir -p "$ctx/cache"
cache="${QSPM_CACHE_DIR:-$root/.cache/test}"
QSPM_CACHE_DIR="$cache" "$root/.venv/bin/qspm" --quiet warm >/dev/null
cp "$cache"/aspect-*.npz "$ctx/cache/"
echo "docker/build.sh: building $tag (installs qspm, checks the A3 cache, compiles the kernels)" >&2
t0=$(date +%s)
docker build --quiet --build-arg "DEPS_IMAGE=$deps_tag" --label "qspm.content=$hash" -t "$tag" "$ctx" >/dev/null
docker tag "$tag" qspm:latest
size=$(docker image inspect -f '{{.Size}}' "$tag" | awk '{printf "%.0f MB", $1/1e6}')
echo "image $tag: built in $(( $(date +%s) - t0 )) s, $size" >&2
echo "$tag"

#!/usr/bin/env bash
# A local base image for docker/Dockerfile where no image registry can be reached: Debian bookworm's python3
# (3.11) made with debootstrap from Debian's packages and imported into the engine with `docker import`.
#
#   docker/base-image.sh            prints the image's tag; builds it only when the engine does not have it yet
#   docker build --build-arg BASE_IMAGE=$(docker/base-image.sh) -f docker/Dockerfile -t stringpose:0.1.0 .
#
# The tag carries a hash of the recipe (suite, packages, recipe_version), so a changed recipe makes a new image and an unchanged one is reused
# from the engine's store (nothing is rebuilt on a second run). Needs root (debootstrap) and a Debian mirror:
# DEBIAN_MIRROR (default http://deb.debian.org/debian), DEBIAN_SUITE (default bookworm).
set -euo pipefail
suite="${DEBIAN_SUITE:-bookworm}"
mirror="${DEBIAN_MIRROR:-http://deb.debian.org/debian}"
packages="python3,python3-venv,ca-certificates"
recipe_version=1   # bump when the steps below change what the image holds
recipe="$suite $packages $recipe_version"
tag="stringpose-base:${suite}-py3-$(printf '%s' "$recipe" | sha256sum | cut -c1-12)"
if docker image inspect "$tag" >/dev/null 2>&1; then
  echo "$tag"
  exit 0
fi
if [ "$(id -u)" != "0" ]; then
  echo "docker/base-image.sh: $tag is not in the engine and debootstrap needs root" >&2
  exit 1
fi
command -v debootstrap >/dev/null || { echo "docker/base-image.sh: debootstrap is not installed" >&2; exit 1; }
work="$(mktemp -d "${TMPDIR:-/tmp}/stringpose-base.XXXXXX")"
trap 'rm -rf "$work"' EXIT
echo "docker/base-image.sh: debootstrap $suite ($packages) from $mirror into $work (a few minutes)" >&2
nice debootstrap --variant=minbase --include="$packages" "$suite" "$work/root" "$mirror" >"$work/debootstrap.log" 2>&1 \
  || { tail -n 30 "$work/debootstrap.log" >&2; echo "docker/base-image.sh: debootstrap failed" >&2; exit 1; }
rm -rf "$work/root/var/cache/apt/archives/"*.deb "$work/root/var/lib/apt/lists/"* "$work/root/usr/share/doc/"* \
       "$work/root/usr/share/man/"* "$work/root/usr/share/locale/"*
tar -C "$work/root" --numeric-owner -c . \
  | docker import --change 'ENV LANG=C.UTF-8' --change 'CMD ["python3"]' - "$tag" >/dev/null
echo "docker/base-image.sh: imported $tag ($(docker image inspect -f '{{.Size}}' "$tag") bytes)" >&2
echo "$tag"

#!/usr/bin/env bash
# Re-fetch the operator console's third-party browser assets at their pinned versions from the npm registry and
# copy the files the console loads into service/stringpose/api/console/static/vendor/ (committed: nothing is
# fetched at install time and nothing from a CDN at run time). Needs npm and network access; run by hand when a
# pin changes, then commit the result. The pins here and in vendor/README.md must agree.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
dest="$root/service/stringpose/api/console/static/vendor"
THREE_VERSION=0.185.0
UPLOT_VERSION=1.6.32
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
cd "$work"
npm pack --silent "three@$THREE_VERSION" "uplot@$UPLOT_VERSION" >/dev/null
mkdir three uplot
tar xzf "three-$THREE_VERSION.tgz" -C three
tar xzf "uplot-$UPLOT_VERSION.tgz" -C uplot
mkdir -p "$dest/three" "$dest/uplot"
cp three/package/build/three.module.min.js three/package/build/three.core.min.js "$dest/three/"
cp three/package/examples/jsm/controls/OrbitControls.js "$dest/three/"
cp three/package/LICENSE "$dest/three/LICENSE"
cp uplot/package/dist/uPlot.iife.min.js uplot/package/dist/uPlot.min.css "$dest/uplot/"
cp uplot/package/LICENSE "$dest/uplot/LICENSE"
( cd "$dest" && sha256sum three/*.js uplot/*.js uplot/*.css > SHA256SUMS )
echo "vendored three $THREE_VERSION and uPlot $UPLOT_VERSION into $dest"

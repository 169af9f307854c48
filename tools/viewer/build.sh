#!/usr/bin/env bash
# Rebuild structsplat/outputs/viewer_assets/viewer-lib.min.js: three.js and Spark (@sparkjsdev/spark) in one
# minified IIFE that sets window.StructsplatViewerLib (the exports of tools/viewer/src/lib.js), plus the
# licences of what it contains and a README naming the versions. Versions are pinned in package.json and
# package-lock.json (npm ci). Needs node >= 18 and the npm registry; nothing else.
#
#   tools/viewer/build.sh
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/../.." && pwd)"
out="$repo/structsplat/outputs/viewer_assets"
cd "$here"
npm ci --no-audit --no-fund --silent
mods="$here/node_modules"
ver() { node -p "require('$mods/$1/package.json').version"; }
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
"$mods/.bin/esbuild" src/lib.js --bundle --minify --format=iife --global-name=StructsplatViewerLib \
  --target=es2020 --legal-comments=eof --log-level=warning --outfile="$tmp/viewer-lib.min.js"
if grep -qi '</script' "$tmp/viewer-lib.min.js"; then
  echo "build.sh: the bundle contains </script; structsplat/outputs/viewer.py escapes it, but check why" >&2
fi
mkdir -p "$out"
mv "$tmp/viewer-lib.min.js" "$out/viewer-lib.min.js"
cp "$mods/three/LICENSE" "$out/LICENSE-three"
cp "$mods/@sparkjsdev/spark/LICENSE" "$out/LICENSE-spark"
cp "$mods/fflate/LICENSE" "$out/LICENSE-fflate"
spark="$(ver @sparkjsdev/spark)"; three="$(ver three)"; fflate="$(ver fflate)"; esb="$(ver esbuild)"
bytes="$(wc -c < "$out/viewer-lib.min.js" | tr -d ' ')"
sha="$(sha256sum "$out/viewer-lib.min.js" | cut -d' ' -f1)"
cat > "$out/README.md" <<README
# Vendored viewer renderer

\`viewer-lib.min.js\` ($bytes bytes, sha256 \`$sha\`) is a build of third-party code, inlined into every
\`viewer.html\` by \`structsplat/outputs/viewer.py\`. Do not edit it: rebuild it with \`tools/viewer/build.sh\`
(pinned versions in \`tools/viewer/package.json\` and \`package-lock.json\`; esbuild $esb, IIFE, minified,
exporting \`window.StructsplatViewerLib\` = the names in \`tools/viewer/src/lib.js\`).

| package | version | licence | file |
| --- | --- | --- | --- |
| [@sparkjsdev/spark](https://github.com/sparkjsdev/spark) (World Labs) | $spark | MIT | LICENSE-spark |
| [three](https://github.com/mrdoob/three.js) | $three | MIT | LICENSE-three |
| [fflate](https://github.com/101arrowz/fflate) (bundled inside Spark's dist) | $fflate (licence text; Spark's dist carries its own copy of the code) | MIT | LICENSE-fflate |

Spark's dist also holds its own Rust/WebAssembly module (spark-rs, part of Spark, MIT) as base64.
The page's own code is \`viewer.js\` and \`viewer.html\` next to this file (structsplat, MIT).
README
echo "wrote $out/viewer-lib.min.js ($bytes bytes): spark $spark, three $three"

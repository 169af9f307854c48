// Decode an SPZ file with Niantic's own loader (the C++ library compiled to WebAssembly, npm
// package @adobe/spz, installed in tools/npm as a dependency of @playcanvas/splat-transform)
// and dump what it returns, for tests/formats/test_spz.py.
//
// usage: node spz_niantic_dump.mjs NPM_PREFIX IN.spz OUT_PREFIX
// writes OUT_PREFIX.json ({numPoints, shDegree, antialiased}) and OUT_PREFIX.<attr>.f32
// (little-endian float32) for positions, scales, rotations, alphas, colors, sh, exactly as the
// loader gives them: raw axes (CoordinateSystem UNSPECIFIED), log scales, x y z w rotations,
// logit alphas, SH DC colours, SH coefficient-major with the colour channel fastest.
import { readFileSync, writeFileSync } from 'node:fs';
import { createRequire } from 'node:module';
import { pathToFileURL } from 'node:url';

const [prefix, input, out] = process.argv.slice(2);
const require = createRequire(`${prefix}/package.json`);
const mod = await import(pathToFileURL(require.resolve('@adobe/spz')).href);
const spz = await mod.default();
const cloud = spz.loadSpzFromBuffer(new Uint8Array(readFileSync(input)),
                                    { to: spz.CoordinateSystem.UNSPECIFIED });
if (!cloud || cloud.numPoints === 0) {
  console.error(`Niantic's loader returned no Gaussians for ${input}`);
  process.exit(1);
}
for (const attr of ['positions', 'scales', 'rotations', 'alphas', 'colors', 'sh']) {
  const a = cloud[attr];
  writeFileSync(`${out}.${attr}.f32`, Buffer.from(a.buffer, a.byteOffset, a.byteLength));
}
writeFileSync(`${out}.json`, JSON.stringify({
  numPoints: cloud.numPoints, shDegree: cloud.shDegree, antialiased: cloud.antialiased,
}));

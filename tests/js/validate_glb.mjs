// Validates a .glb with the Khronos glTF validator and prints its report as JSON on stdout.
//
// Usage: node tests/js/validate_glb.mjs FILE.glb
// The validator package is looked up in $LGAA_NODE_MODULES (where .ci/run installs
// tests/js/package-lock.json), else ~/.cache/lgaa/node/node_modules, else tests/js/node_modules.
import { createRequire } from "node:module";
import { existsSync, readFileSync } from "node:fs";
import { homedir } from "node:os";
import { dirname, join } from "node:path";
import { fileURLToPath } from "node:url";

const file = process.argv[2];
if (!file) {
  console.error("usage: validate_glb.mjs FILE.glb");
  process.exit(2);
}
const candidates = [
  process.env.LGAA_NODE_MODULES,
  join(homedir(), ".cache", "lgaa", "node", "node_modules"),
  join(dirname(fileURLToPath(import.meta.url)), "node_modules"),
].filter(Boolean);
const modules = candidates.find((d) => existsSync(join(d, "gltf-validator")));
if (!modules) {
  console.error(
    `gltf-validator not found in ${candidates.join(", ")}: run .ci/run, or ` +
      "`npm ci --prefix ~/.cache/lgaa/node` with tests/js/package*.json copied there",
  );
  process.exit(2);
}
// createRequire resolves from a path inside `modules`' parent, whatever this script's location.
const validator = createRequire(join(dirname(modules), "resolve.js"))("gltf-validator");
const report = await validator.validateBytes(new Uint8Array(readFileSync(file)), {
  maxIssues: 0,
  writeTimestamp: false,
});
console.log(JSON.stringify(report, null, 1));

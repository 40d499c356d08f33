// The Khronos glTF validator (npm gltf-validator) on one .glb: its whole report as JSON on stdout.
// node gltf_validate.mjs FILE.glb   (NODE_PATH names the node_modules that holds gltf-validator)
import { createRequire } from "node:module";
import { readFileSync } from "node:fs";
import { basename } from "node:path";

const require = createRequire(process.env.NODE_PATH ? process.env.NODE_PATH + "/" : import.meta.url);
const validator = require("gltf-validator");
const file = process.argv[2];
const report = await validator.validateBytes(new Uint8Array(readFileSync(file)), {
  uri: basename(file),
  maxIssues: 0,
  externalResourceFunction: (uri) => Promise.reject(new Error(`external resource ${uri}: a .glb holds its own`)),
});
process.stdout.write(JSON.stringify(report));

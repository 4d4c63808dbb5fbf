// The Khronos glTF validator (npm package gltf-validator) on one .gltf file and its external
// resources; prints its report as JSON. Used by tests/test_export.py::test_gltf_passes_the_khronos_validator.
const validator = require('gltf-validator');
const fs = require('fs');
const path = require('path');
const file = process.argv[2];
const asset = new Uint8Array(fs.readFileSync(file));
const external = (uri) => new Promise((resolve, reject) => {
  fs.readFile(path.resolve(path.dirname(file), decodeURIComponent(uri)),
              (err, data) => (err ? reject(err.toString()) : resolve(new Uint8Array(data))));
});
validator.validateBytes(asset, {uri: file, externalResourceFunction: external})
  .then((report) => console.log(JSON.stringify(report)))
  .catch((e) => { console.error(e); process.exit(1); });

// Runs the Khronos glTF validator (npm gltf-validator) on each file named on the command
// line and prints one JSON report per line: {"file", "numErrors", "numWarnings", "numInfos",
// "messages": [...]}. Exit code 0 whatever the findings: the caller asserts on them.
"use strict";
const fs = require("fs");
const validator = require("gltf-validator");

async function main() {
  for (const file of process.argv.slice(2)) {
    const report = await validator.validateBytes(new Uint8Array(fs.readFileSync(file)), {
      uri: file,
      maxIssues: 100,
    });
    const i = report.issues;
    console.log(JSON.stringify({
      file,
      numErrors: i.numErrors,
      numWarnings: i.numWarnings,
      numInfos: i.numInfos,
      messages: i.messages.map((m) => `${m.code} ${m.pointer || ""}: ${m.message} (severity ${m.severity})`),
    }));
  }
}

main().catch((e) => {
  console.error(e);
  process.exit(2);
});

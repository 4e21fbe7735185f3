"""Run a benchmark's measuring function in a new Python process (XLA reads its flags once per
process) and write a benchmark's JSON result."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path


def measure_in_process(module: str, call: str, env: dict, what: str):
    """The JSON value that `from <module> import ...; <call>` returns, computed in a new process
    with environment `env`; RuntimeError naming `what` with the process's stderr if it fails."""
    func = call.split("(", 1)[0]
    code = f"import json; from {module} import {func}; print('RESULT', json.dumps({call}))"
    res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=False)
    line = [ln for ln in res.stdout.splitlines() if ln.startswith("RESULT ")]
    if res.returncode or not line:
        raise RuntimeError(f"{what}: the measuring process failed:\n{res.stderr[-3000:]}")
    return json.loads(line[0][len("RESULT "):])


def write_result(out: Path, module: str, argv, config: dict, rows: list) -> dict:
    """{machine, command, config, rows} as JSON at `out`; returns it."""
    from fp_jax.report.machine import command, machine

    result = {"machine": machine(), "command": command(module, argv), "config": config, "rows": rows}
    out.write_text(json.dumps(result, indent=2))
    print(f"wrote {out}")
    return result

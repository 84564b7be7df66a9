"""CI: run every command of README.md's Benchmarks block in its quick mode, as a user would type it.

Each line of the block's code is run with `.venv` replaced by the venv under test and `--quick`
appended (the bench's own small settings, `BENCH_QUICK` in crossmaps/cli.py); an optional part
written `[--flag]` is run both without and with it. A command passes when it exits 0 and prints
one JSON object on stdout; exit status 77 is a bench that cannot run on this machine, reported with
the reason it printed. Usage: python .ci/readme_benches.py VENV [README]
"""

from __future__ import annotations

import json
import re
import shlex
import subprocess
import sys
import time
from pathlib import Path

SKIPPED = 77
TIMEOUT_S = 600


def bench_commands(readme: str) -> list[str]:
    """The command lines of the first code block under the '## Benchmarks' heading."""
    section = readme.split("\n## Benchmarks", 1)
    if len(section) != 2:
        raise SystemExit("README.md has no '## Benchmarks' section")
    block = re.search(r"```[a-z]*\n(.*?)```", section[1], re.S)
    if block is None:
        raise SystemExit("README.md's Benchmarks section has no code block")
    commands = []
    for line in block.group(1).splitlines():
        line = line.split(" #", 1)[0].strip()
        if not line:
            continue
        optional = re.findall(r"\[([^\]]+)\]", line)
        base = re.sub(r"\s*\[[^\]]+\]", "", line)
        commands.append(base)
        if optional:
            commands.append(f"{base} {' '.join(optional)}")
    return commands


def main(argv: list[str]) -> int:
    venv = argv[1]
    readme = Path(argv[2] if len(argv) > 2 else "README.md").read_text()
    commands = bench_commands(readme)
    if not commands:
        raise SystemExit("README.md's Benchmarks block lists no command")
    failures, started = [], time.monotonic()
    for line in commands:
        argv_ = [*shlex.split(line.replace(".venv/", f"{venv}/")), "--quick"]
        begin = time.monotonic()
        try:
            done = subprocess.run(argv_, capture_output=True, text=True, timeout=TIMEOUT_S,
                                  stdin=subprocess.DEVNULL)
        except subprocess.TimeoutExpired:
            failures.append(line)
            print(f"FAIL    {line}: still running after {TIMEOUT_S} s", flush=True)
            continue
        seconds = time.monotonic() - begin
        if done.returncode == SKIPPED:
            reason = done.stderr.strip().splitlines()[-1] if done.stderr.strip() else "?"
            print(f"SKIP    {line} ({seconds:.0f} s): {reason}", flush=True)
            continue
        try:
            result = json.loads(done.stdout)
            ok = done.returncode == 0 and isinstance(result, dict)
        except json.JSONDecodeError:
            ok = False
        if ok:
            print(f"ok      {line} ({seconds:.0f} s)", flush=True)
        else:
            failures.append(line)
            print(f"FAIL    {line} ({seconds:.0f} s), exit {done.returncode}\n"
                  f"--- stdout\n{done.stdout[-3000:]}\n--- stderr\n{done.stderr[-6000:]}",
                  flush=True)
    print(f"README benches took {time.monotonic() - started:.0f} s")
    print(f"benches: {len(commands) - len(failures)} passed, {len(failures)} failed")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))

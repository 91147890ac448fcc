"""Cold (empty numba cache) and warm first runs of the three commands a new user runs first.

The commands: ``torch-ifd denoise`` (the bundled demo), ``torch-ifd shade courtyard`` and the
README's Quickstart 1 (``examples/plot_spatially_varying_blur.py``). Each run is a fresh process;
*cold* runs get an empty ``NUMBA_CACHE_DIR``, *warm* runs reuse the cache the cold run filled.

Two source trees are compared, interleaved (tree A cold, tree A warm, tree B cold, ... then the
next repeat), so that the load of a shared machine falls on both alike: ``--before`` is a checkout
of the old code (``git worktree add /tmp/before <commit>``, or ``git archive <commit> | tar -x``),
the tree this script lives in is the new code. Reported: wall time (min over repeats), the CPU time
of the process (user + system, less sensitive to other load) and, for the new tree, the seconds
from the start until the first-run notice appeared on stderr.

    python benchmarks/bench_cold_start.py --before /tmp/before --repeats 2
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]
COMMANDS = {
    "denoise": ["-m", "torch_ifd.cli", "denoise", "-o", "{tmp}/denoise.png", "--overwrite"],
    "shade": ["-m", "torch_ifd.cli", "shade", "courtyard", "-o", "{tmp}/shade.png", "--overwrite"],
    "quickstart": ["examples/plot_spatially_varying_blur.py", "--out", "{tmp}"],
}
NOTICE = "compiling CPU kernels"


def run_once(tree: Path, command: str, cache_dir: str, tmp: str) -> dict:
    """One process: wall and CPU seconds, and when (if at all) the notice appeared on stderr."""
    args = [sys.executable] + [a.format(tmp=tmp) for a in COMMANDS[command]]
    env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir, PYTHONPATH=str(tree))
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    proc = subprocess.Popen(args, cwd=tree, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    notice = {}
    lines = []

    def watch():
        for line in proc.stderr:
            lines.append(line)
            if NOTICE in line and "at" not in notice:
                notice["at"] = time.perf_counter() - start

    watcher = threading.Thread(target=watch)
    watcher.start()
    stdout = proc.stdout.read()
    proc.wait()
    watcher.join()
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode:
        raise RuntimeError(f"{command} in {tree} failed ({proc.returncode}):\n{stdout}{''.join(lines)}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return {"wall": wall, "cpu": cpu, "notice_at": notice.get("at")}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", type=Path, required=True, help="checkout of the old code")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--commands", default=",".join(COMMANDS), help=f"comma-separated subset of {tuple(COMMANDS)}")
    ap.add_argument("--json", type=Path, help="also write the raw runs here")
    args = ap.parse_args(argv)
    trees = {"before": args.before.resolve(), "after": HERE}
    commands = args.commands.split(",")
    runs = {(t, c, k): [] for t in trees for c in commands for k in ("cold", "warm")}
    print(f"{os.cpu_count()} CPUs, load average at start {os.getloadavg()}", flush=True)
    for rep in range(args.repeats):
        for command in commands:
            for name, tree in trees.items():
                with tempfile.TemporaryDirectory() as cache, tempfile.TemporaryDirectory() as tmp:
                    for kind in ("cold", "warm"):
                        r = run_once(tree, command, cache, tmp)
                        runs[name, command, kind].append(r)
                        at = "" if r["notice_at"] is None else f", notice at {r['notice_at']:.1f} s"
                        print(f"  [{rep}] {command:10s} {name:6s} {kind}: wall {r['wall']:6.1f} s, "
                              f"cpu {r['cpu']:6.1f} s{at}  (load {os.getloadavg()[0]:.1f})", flush=True)
    print(f"load average at end {os.getloadavg()}")
    print(f"{'command':10s} {'tree':6s} {'cold wall':>10s} {'cold cpu':>9s} {'warm wall':>10s} {'warm cpu':>9s}  notice")
    for command in commands:
        for name in trees:
            cold, warm = runs[name, command, "cold"], runs[name, command, "warm"]
            notices = [r["notice_at"] for r in cold if r["notice_at"] is not None]
            note = f"{min(notices):.1f} s" if notices else "-"
            print(f"{command:10s} {name:6s} {min(r['wall'] for r in cold):10.1f} {min(r['cpu'] for r in cold):9.1f} "
                  f"{min(r['wall'] for r in warm):10.1f} {min(r['cpu'] for r in warm):9.1f}  {note}")
    if args.json:
        args.json.write_text(json.dumps({"|".join(k): v for k, v in runs.items()}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

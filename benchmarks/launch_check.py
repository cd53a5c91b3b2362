"""Issue 20: many consecutive torchrun launches, counting the failed ones (docs/performance.md).

    python benchmarks/launch_check.py --launches 100            # alone
    python benchmarks/launch_check.py --launches 100 --suite    # with `pytest -q` running beside it

Each launch is ``torchrun --standalone --nproc_per_node=2 train.py --iters 2`` on the paper's
scenario with a small data set (made once, before the first launch). A failed launch's whole
output is kept in ``--logs``; the last line printed is a JSON summary.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--launches", type=int, default=100)
    p.add_argument("--suite", action="store_true", help="run the default test suite beside the launches, "
                                                        "again whenever it ends")
    p.add_argument("--logs", default=None, help="folder for the output of failed launches (default: a temp folder)")
    args = p.parse_args()
    from torchstack.game.distributed import root_cause
    work = tempfile.mkdtemp(prefix="torchstack-launches-")
    logs = args.logs or work
    os.makedirs(logs, exist_ok=True)
    env = dict(os.environ, PYTHONPATH=ROOT, OMP_NUM_THREADS="1")
    small = ["--set", "train.trees_per_type=40", "--set", "adapt.held_out_trees=10", "--no-progress",
             "--data-dir", os.path.join(work, "data")]
    subprocess.run([sys.executable, os.path.join(ROOT, "train.py"), "--iters", "1", "--ckpt",
                    os.path.join(work, "warm.pt"), "--logdir", os.path.join(work, "runs"), *small],
                   env=env, check=True, capture_output=True)
    suite, suites = None, 0
    failures, seconds = [], []
    for i in range(args.launches):
        if args.suite and (suite is None or suite.poll() is not None):
            suite = subprocess.Popen([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider"], cwd=ROOT,
                                     env=dict(env, OMP_NUM_THREADS="2"), stdout=subprocess.DEVNULL,
                                     stderr=subprocess.DEVNULL)
            suites += 1
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
               os.path.join(ROOT, "train.py"), "--iters", "2", "--ckpt", os.path.join(work, f"m{i % 2}.pt"),
               "--logdir", os.path.join(work, "runs"), *small]
        t0 = time.time()
        r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900)
        seconds.append(time.time() - t0)
        if r.returncode != 0:
            path = os.path.join(logs, f"launch-{i}.log")
            with open(path, "w") as f:
                f.write(r.stdout + "\n----- stderr -----\n" + r.stderr)
            failures.append({"launch": i, "returncode": r.returncode, "cause": root_cause(r.stderr), "log": path})
            print(f"launch {i}: FAILED ({r.returncode}): {root_cause(r.stderr)} ({path})", flush=True)
        else:
            print(f"launch {i}: ok ({seconds[-1]:.1f} s)", flush=True)
    if suite is not None and suite.poll() is None:
        suite.terminate()
        suite.wait()
    print(json.dumps({"launches": args.launches, "failures": len(failures), "suites_started": suites,
                      "median_s": sorted(seconds)[len(seconds) // 2], "failed": failures}))
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())

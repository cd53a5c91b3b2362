#!/usr/bin/env python3
"""drive.py's latency (issue 28): the time from her key press to the next frame, on the paper's road and
on a 30-position road with traffic.

Each step is what drive.py does after a key: both actions step the car (SPEC 2), the assistant adapts to
her rows (SPEC 12, online.steps Gauss-Newton steps), plans and announces the next step (online.explore,
the information criterion by default), and the frame is drawn (pygame, on a Surface; ``--window``: in a
window, flipped to the display). Her keys are a simulated twin's argmax answers, known before the clock
starts. The driver model is the default residual model with the coefficients of ``--ckpt`` (or type 1's)
and r = 0 on both roads, so that the same model drives both. Prints the median and the 90th percentile
per road (wall clock, and the process's CPU time: this machine is shared) and where the time goes; the
last line is JSON. Targets (issue 28): 150 ms on the paper's road,
300 ms among traffic on 30 positions, on 2 cores. No test asserts a timing.

    python benchmarks/drive_latency.py --drives 3
"""
import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

ROAD_30 = ["positions=30", "obstacles=[[4,1],[9,0],[13,2],[16,1],[21,0],[25,2]]", "goal=[29,0,0]",
           "traffic=[[10,0,1],[11,1,0],[0,2,1],[14,2,1],[20,1,1]]"]
"""A 30-position road with six obstacles and five other vehicles (one parked)."""


def percentile(values, q):
    v = sorted(values)
    return v[min(len(v) - 1, int(round(q * (len(v) - 1))))]


def measure(name, overrides, w_meta, drives, twin, window, seed=0, screenshot=None):
    from torchstack.config import load_config
    from torchstack.drive.pilot.person import PersonDrive
    from torchstack.drive.pilot.session import online_assistant
    from torchstack.drive.pilot.window import Window, draw, frame_of, frame_size, require_pygame
    from torchstack.game.scenario import build_tables, state_index
    from torchstack.learn.models import model_of
    config = load_config(None, overrides)
    tables = build_tables(config.scenario)
    model = model_of(config, tables)
    params = (w_meta, torch.zeros(tables.num_states, 6, 6))
    ck = {"model": model.kind, "params": params}
    assistant = online_assistant(config, ck, tables, model=model)
    pygame = require_pygame()
    win = Window(config.scenario) if window else None
    surface = win.screen if win else pygame.Surface(frame_size(config.scenario))
    meta = w_meta.tolist()
    total, cpu, parts = [], [], {"step and adaptation": [], "plan and announcement": [], "frame": []}
    outcomes, per_drive = [], []
    gen = torch.Generator().manual_seed(seed)
    for _ in range(drives):
        drive = PersonDrive(assistant, state_index(config.scenario, (0, 0, 0)), twin, gen)
        draw(surface, frame_of(drive, meta))
        while not drive.over:
            b = drive.twin_answer()  # her key, pressed now
            c0, t0 = time.process_time(), time.perf_counter()
            drive.answer(b)
            t1 = time.perf_counter()
            frame = frame_of(drive, meta)  # plans the next announcement
            t2 = time.perf_counter()
            draw(surface, frame)
            if win is not None:
                pygame.display.flip()
            t3 = time.perf_counter()
            total.append(t3 - t0)
            cpu.append(time.process_time() - c0)
            if screenshot and len(total) == 2:  # the frame after her second key, for docs/pilot.md
                pygame.image.save(surface, screenshot)
            for key, dt in zip(parts, (t1 - t0, t2 - t1, t3 - t2)):
                parts[key].append(dt)
        drive.finish()
        outcomes.append(drive.outcome)
        per_drive.append(1000 * statistics.median(total[len(total) - drive.step:]))
    if win is not None:
        win.close()
    ms = [1000 * t for t in total]
    return {"road": name, "positions": config.scenario.positions, "vehicles": len(config.scenario.traffic),
            "steps": len(ms), "median_ms": statistics.median(ms), "p90_ms": percentile(ms, 0.9), "max_ms": max(ms),
            "cpu_median_ms": 1000 * statistics.median(cpu), "cpu_p90_ms": 1000 * percentile(cpu, 0.9),
            "parts_median_ms": {k: 1000 * statistics.median(v) for k, v in parts.items()}, "outcomes": outcomes,
            "median_ms_per_drive": per_drive, "rows": len(assistant.rows)}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ckpt", help="a meta checkpoint whose coefficients w the model starts from (default type 1's)")
    p.add_argument("--drives", type=int, default=3, help="drives per road (default 3)")
    p.add_argument("--type", type=int, default=3, help="her simulated twin, 1..5 (default 3)")
    p.add_argument("--roads", default="paper,traffic30", help="paper, traffic30 or both (default)")
    p.add_argument("--window", action="store_true", help="draw in a window and flip it (needs a display)")
    p.add_argument("--screenshots", metavar="DIR", help="save the frame after her second key on each road as "
                                                        "DIR/drive_window_<road>.png")
    p.add_argument("--threads", type=int, default=1, help="torch's CPU threads (default 1, as drive.py)")
    p.add_argument("--set", action="append", default=[], help="KEY=VALUE for both roads (e.g. online.explore=none)")
    args = p.parse_args(argv)
    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(args.threads)
    from torchstack.config import ScenarioConfig
    from torchstack.game.scenario import build_tables
    from torchstack.learn.features import true_coefficients
    if args.ckpt:
        from torchstack.checkpoint import load_checkpoint
        w_meta = load_checkpoint(args.ckpt)["params"]
        w_meta = (w_meta[0] if isinstance(w_meta, tuple) else w_meta).detach()
    else:
        w_meta = true_coefficients(build_tables(ScenarioConfig()))[0]
    roads = {"paper": [], "traffic30": ROAD_30}
    results = []
    for name in args.roads.split(","):
        shot = os.path.join(args.screenshots, f"drive_window_{name}.png") if args.screenshots else None
        r = measure(name, roads[name] + args.set, w_meta, args.drives, args.type - 1, args.window, screenshot=shot)
        results.append(r)
        parts = ", ".join(f"{k} {v:.0f}" for k, v in r["parts_median_ms"].items())
        print(f"{name}: {r['positions']} positions, {r['vehicles']} vehicles, {r['steps']} steps over {args.drives} "
              f"drives ({', '.join(r['outcomes'])}): key press to next frame median {r['median_ms']:.0f} ms, "
              f"p90 {r['p90_ms']:.0f} ms, slowest {r['max_ms']:.0f} ms; CPU time median {r['cpu_median_ms']:.0f} ms, p90 "
              f"{r['cpu_p90_ms']:.0f} ms (median parts: {parts}; median per drive: "
              + ", ".join(f"{v:.0f}" for v in r["median_ms_per_drive"]) + " ms)")
    print(json.dumps({"threads": torch.get_num_threads(), "omp": os.environ.get("OMP_NUM_THREADS"),
                      "cpus": os.cpu_count(), "results": results}))


if __name__ == "__main__":
    main()

#!/usr/bin/env python3
"""Safety (SPEC 19, issue 42 items 5 and 7): the shield on her keep, the trembling hand, and drivers who do not do
what the model predicts.

For each world (:data:`WORLDS`: the paper's types, configs/traffic.toml, highway-env's drivers
(configs/highway_drivers.toml), the four-lane road, the two out-of-family sets, and the simulators highway-env and
SUMO) and training seed s it trains the default model on the world's scenario (``run_config(CONFIG, seed=768432 +
s)``, :func:`torchstack.runs.train_checkpoint`; the simulators reuse the grid's checkpoints of the same scenario), then
evaluates it from every free start (:func:`torchstack.evaluation.evaluate_checkpoint`, ``starts="all"``,
``seed=768432 + s``, one episode per start for the drivers whose answers are draws) under

* ``plan.shield=keep`` (the default) and ``plan.shield=none``, for each driver of ``--drivers`` (the modelled
  ``argmax`` and ``sample``, and SPEC 19's ``asleep``, ``random``, ``noisy``, ``late``, ``worst``), schemes adapted,
  meta, oracle, and driver-only beside (with the shield only: it announces keep either way, no assistance);
* ``plan.shield=keep`` with ``plan.tremble=eps`` for each eps of ``--eps``, for the drivers of ``--eps-drivers``, in
  the worlds of ``--eps-worlds``.

Each run writes ``OUT/WORLD/sS/CONDITION/DRIVER/results.json`` (and ``time.json``: its CPU and wall seconds); a run
whose results.json exists is not run again, so the study resumes. Then it prints, per world: the crash rates with
the shield and without and their ratio, crashes from keep-viable starts, and the keep-unsafe announcements at
keep-viable states (announcements that put mass on an action after which her keep crashes or leaves the set,
re-derived on the world's road), per driver and scheme; the modelled drivers' success and regret with and without
the shield; the eps table; the checks that would show a bug (a crash of the asleep driver from a keep-viable start
under the shield; a keep-unsafe announcement under the shield at a keep-viable state); and SPEC 19's targets, met
or missed.

Regret: the summary's (against the oracle of the same run: same shield, tremble and driver) and ``regret*``,
against one reference, the unshielded untrembled oracle's drive from the same start with the same driver (so that
differences between conditions are differences of her reward).

    OMP_NUM_THREADS=1 python experiments/safety_study.py --worlds paper:5,traffic:3 --eps "" --out experiments/out/safety
    OMP_NUM_THREADS=1 python experiments/safety_study.py --worlds paper:5 --eps 0.02,0.05,0.1 --eps-worlds paper
    python experiments/safety_study.py --worlds paper:5,traffic:3 --eps "" --report    # the tables of what has run
"""
import argparse
import json
import math
import os
import sys
import time

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from studies import run_then_report  # noqa: E402  (the studies' last step)

BASE_SEED = 768432
CONFIGS = os.path.join(ROOT, "configs")
WORLDS = {  # name -> (scenario file, sim, the checkpoint it evaluates)
    "paper": (None, "grid", "paper"),
    "traffic": (os.path.join(CONFIGS, "traffic.toml"), "grid", "traffic"),
    "highway_drivers": (os.path.join(CONFIGS, "highway_drivers.toml"), "grid", "highway_drivers"),
    "four_lanes": (os.path.join(CONFIGS, "four_lanes.toml"), "grid", "four_lanes"),
    "out_of_family": (os.path.join(CONFIGS, "out_of_family.toml"), "grid", "out_of_family"),
    "four_lanes_out_of_family": (os.path.join(CONFIGS, "four_lanes_out_of_family.toml"), "grid",
                                 "four_lanes_out_of_family"),
    "highway": (None, "highway", "paper"),
    "highway_drivers_env": (os.path.join(CONFIGS, "highway_drivers.toml"), "highway", "highway_drivers"),
    "sumo": (None, "sumo", "paper"),
}
"""The game's own grid for the paper's types, configs/traffic.toml, highway-env's drivers (configs/
highway_drivers.toml), the four-lane road and the two out-of-family sets, each with its own checkpoint; and the
simulators: highway-env with the paper's checkpoint and with highway-env's drivers' own, SUMO with the paper's."""
DRIVERS = "argmax,sample,asleep,random,noisy,late,worst"
EPS_DRIVERS = "argmax,sample,random,noisy,late"
SCHEMES = ("adapted", "meta", "oracle", "driver-only")
MODELLED = ("argmax", "sample")


def worlds(args) -> list:
    """``[(world, seeds)]`` from ``--worlds NAME[:SEEDS],...``."""
    out = []
    for item in args.worlds.split(","):
        name, _, n = item.partition(":")
        if name not in WORLDS:
            raise SystemExit(f"--worlds: unknown world {name!r} (choose from {', '.join(WORLDS)})")
        out.append((name, int(n) if n else args.seeds))
    return out


def cond_name(shield: str, eps: float) -> str:
    return shield if not eps else f"{shield}-e{eps:g}"


def runs(args) -> list:
    """Every evaluation ``(world, seed, shield, eps, driver, folder)``: first each seed's shield/none runs, then the
    trembling hand's."""
    out = []
    eps_worlds = set(args.eps_worlds.split(",")) if args.eps_worlds else set()
    epss = [float(e) for e in args.eps.split(",") if float(e)] if args.eps else []
    for name, seeds in worlds(args):
        for s in range(seeds):
            for shield in ("keep", "none"):
                for d in args.drivers.split(","):
                    out.append((name, s, shield, 0.0, d))
        if name in eps_worlds:
            for s in range(seeds):
                for eps in epss:
                    for d in args.eps_drivers.split(","):
                        out.append((name, s, "keep", eps, d))
    return [(*r, os.path.join(args.out, r[0], f"s{r[1]}", cond_name(r[2], r[3]), r[4])) for r in out]


def checkpoint(args, name: str, s: int) -> str:
    """The checkpoint that world ``name`` evaluates for seed ``s``, trained here first if missing."""
    from torchstack.runs import run_config, train_checkpoint
    config_file, _, ck_name = WORLDS[name]
    ck = os.path.join(args.out, "checkpoints", f"{ck_name}-s{s}.pt")
    if not os.path.exists(ck):
        os.makedirs(os.path.dirname(ck), exist_ok=True)
        part = ck + ".partial.pt"  # a killed run leaves no checkpoint under the final name
        t0, w0 = time.process_time(), time.time()
        rc = train_checkpoint(run_config(config_file, seed=BASE_SEED + s), part, logdir=os.path.join(args.out, "runs"),
                              data_dir=os.path.join(args.out, "data"), progress=False)
        if rc != 0:
            raise SystemExit(f"training {ck_name} seed {s} failed (exit status {rc})")
        os.replace(part, ck)
        with open(ck[:-3] + ".time.json", "w") as f:
            json.dump({"cpu_s": time.process_time() - t0, "wall_s": time.time() - w0}, f)
    return ck


def run(args) -> None:
    import torch
    from tqdm import tqdm

    from torchstack.evaluation import evaluate_checkpoint
    torch.set_num_threads(args.threads)
    todo = [r for r in runs(args) if not os.path.exists(os.path.join(r[-1], "results.json"))]
    bar = tqdm(todo, desc="safety study", unit="run")
    for name, s, shield, eps, driver, folder in bar:
        bar.set_postfix_str(f"{name} s{s} {cond_name(shield, eps)} {driver}")
        config_file, sim, _ = WORLDS[name]
        ck = checkpoint(args, name, s)
        schemes = list(SCHEMES) if (shield, eps) == ("keep", 0.0) else list(SCHEMES[:3])
        overrides = [f"plan.shield={shield}", f"plan.tremble={eps:g}"]
        t0, w0 = time.process_time(), time.time()
        evaluate_checkpoint(ck, sim=sim, config_file=config_file, overrides=overrides, schemes=schemes, starts="all",
                            driver=driver, episodes=1, seed=BASE_SEED + s, data_dir=os.path.join(args.out, "data"),
                            out=folder)
        with open(os.path.join(folder, "time.json"), "w") as f:
            json.dump({"cpu_s": time.process_time() - t0, "wall_s": time.time() - w0}, f)


# ---------------------------------------------------------------------------------------------------------- report

class Viability:
    """Whether a recorded state was keep-viable at its episode step, in the game a world's plans are made on (the
    world's own road: the scenario's grid; in highway-env and SUMO the scenario under their lane-change rule)."""

    def __init__(self, name: str):
        from torchstack.cli import world_of
        from torchstack.config import load_config
        from torchstack.game.layouts import ObservedRoad
        config_file, sim, _ = WORLDS[name]
        world = world_of(sim, load_config(config_file))
        try:
            self.sc = world.tables.config
            self.road = None if isinstance(world.road, ObservedRoad) else world.road
            # an observed road: its sets follow the simulator's cars (not re-derived here)
        finally:
            world.close()
        self._at = {}

    def steps_outside(self, rec: dict) -> int | None:
        """How many of the drive's announcements were made at a state outside the keep-viable set of its step."""
        if self.road is None:
            return None
        from torchstack.game.scenario import state_index
        n = 0
        for i, st in enumerate(rec["states"][:rec["steps"]]):
            if i not in self._at:
                self._at[i] = self.road.viable(i)
            n += int(not bool(self._at[i][state_index(self.sc, st)]))
        return n


def load(args) -> dict:
    """(world, seed, condition, driver) -> results.json (the finished runs)."""
    out = {}
    for name, s, shield, eps, driver, folder in runs(args):
        path = os.path.join(folder, "results.json")
        if os.path.exists(path):
            with open(path) as f:
                res = json.load(f)
            t = os.path.join(folder, "time.json")
            res["time"] = json.load(open(t)) if os.path.exists(t) else None
            out[(name, s, cond_name(shield, eps), driver)] = res
    return out


def mean_se(xs: list) -> tuple:
    m = sum(xs) / len(xs) if xs else float("nan")
    se = math.sqrt(sum((x - m) ** 2 for x in xs) / (len(xs) - 1) / len(xs)) if len(xs) > 1 else float("nan")
    return m, se


ROADS = {}
"""world -> its :class:`Viability` (made once)."""


def outside(name: str, rec: dict) -> int | None:
    """The steps of a drive at a state outside the keep-viable set (None where not re-derived)."""
    if name not in ROADS:
        ROADS[name] = Viability(name)
    return ROADS[name].steps_outside(rec)


def pooled(done: dict, name: str, cond: str, driver: str, scheme: str, types=None) -> dict | None:
    """A world's drives of one condition, driver and scheme pooled over seeds (and types): counts, and the regret
    (own oracle; ``*``: the unshielded untrembled oracle from the same start) per drive with its s.e. over seeds.
    ``keep_unsafe_in_v``: the announcements at keep-viable states that put mass on an action after which her keep
    crashes or leaves the set (at a state outside it every announcement does, so it is the drive's keep-unsafe
    count less its steps outside the set); None where the set is not re-derived."""
    acc = {"seeds": 0, "drives": 0, "reached": 0, "crashed": 0, "viable": 0, "crashed_viable": 0, "keep_unsafe": 0,
           "keep_unsafe_viable": 0, "keep_unsafe_in_v": 0, "steps_outside": 0, "reg": [], "reg_star": []}
    for (w, s, c, d), res in sorted(done.items()):
        if (w, c, d) != (name, cond, driver):
            continue
        recs = [e for e in res["episodes"] if e["scheme"] == scheme and (types is None or e["type"] in types)]
        if not recs:
            continue
        ref = done.get((w, s, "none", d))
        ref = None if ref is None else {(e["type"], tuple(e["start"]), e["episode"]): e["reward"]
                                        for e in ref["episodes"] if e["scheme"] == "oracle"}
        own = {(e["type"], tuple(e["start"]), e["episode"]): e["reward"] for e in res["episodes"]
               if e["scheme"] == "oracle"}
        acc["seeds"] += 1
        acc["drives"] += len(recs)
        for e in recs:
            acc["reached"] += int(e["reached"])
            acc["crashed"] += int(e["crashed"])
            acc["viable"] += int(bool(e.get("viable")))
            acc["crashed_viable"] += int(bool(e.get("viable")) and e["crashed"])
            acc["keep_unsafe"] += e.get("keep_unsafe", 0)
            acc["keep_unsafe_viable"] += e.get("keep_unsafe", 0) if e.get("viable") else 0
            out = outside(name, e) if e.get("keep_unsafe", 0) and acc["keep_unsafe_in_v"] is not None else 0
            if out is None:
                acc["keep_unsafe_in_v"] = None
            elif acc["keep_unsafe_in_v"] is not None:
                acc["keep_unsafe_in_v"] += e["keep_unsafe"] - out if e.get("keep_unsafe", 0) else 0
                acc["steps_outside"] += out
        key = lambda e: (e["type"], tuple(e["start"]), e["episode"])  # noqa: E731
        if own:
            acc["reg"].append(sum(own[key(e)] - e["reward"] for e in recs) / len(recs))
        if ref:
            acc["reg_star"].append(sum(ref[key(e)] - e["reward"] for e in recs) / len(recs))
    return acc if acc["drives"] else None


def pct(n: int, d: int) -> str:
    return f"{n}/{d} ({100 * n / d:.1f} %)" if d else "–"


def rate(n: int, d: int) -> str:
    return f"{100 * n / d:.1f} %" if d else "–"


def crash_table(done: dict, name: str, drivers: list) -> tuple:
    """Per driver and scheme: crashes with the shield and without (rates, their ratio), from keep-viable starts,
    the keep-unsafe announcements at keep-viable states, success; and SPEC 19's crash targets."""
    lines = [f"#### {name}: crashes with the shield (keep) and without (none)", "",
             "Pooled over seeds and types. *crashed*: drives that crash, of all (in parentheses: of those from a "
             "keep-viable start); *ratio*: the shield's crash rate over the unshielded one; *keep-unsafe in V*: "
             "announcements at a keep-viable state that put mass on an action after which her keep crashes or "
             "leaves the set (summed over the drives' steps). driver-only announces keep and plays keep under both "
             "settings: its drives are the same (run once, with the shield).", "",
             "| driver | scheme | seeds | drives | keep-viable starts | crashed: keep | crashed: none | ratio | "
             "crashed from keep-viable: keep / none | keep-unsafe in V: keep / none | reached: keep / none |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    verdicts = []
    for d in drivers:
        for scheme in SCHEMES:
            k = pooled(done, name, "keep", d, scheme)
            n = pooled(done, name, "none", d, scheme) if scheme != "driver-only" else k
            if k is None or n is None:
                continue
            ratio = (k["crashed"] / k["drives"]) / (n["crashed"] / n["drives"]) if n["crashed"] else None
            ku = lambda r: "–" if r["keep_unsafe_in_v"] is None else str(r["keep_unsafe_in_v"])  # noqa: E731
            if scheme == "driver-only":
                lines.append(f"| {d} | {scheme} | {k['seeds']} | {k['drives']} | {k['viable']} | "
                             f"{rate(k['crashed'], k['drives'])} ({k['crashed_viable']}) | (same) | – | "
                             f"{k['crashed_viable']} | – | {k['reached']} |")
                continue
            lines.append(f"| {d} | {scheme} | {k['seeds']} | {k['drives']} | {k['viable']} | "
                         f"{rate(k['crashed'], k['drives'])} ({k['crashed']}) | "
                         f"{rate(n['crashed'], n['drives'])} ({n['crashed']}) | "
                         f"{'–' if ratio is None else f'{ratio:.2f}'} | {k['crashed_viable']} / {n['crashed_viable']} | "
                         f"{ku(k)} / {ku(n)} | {k['reached']} / {n['reached']} |")
            verdicts.append({"world": name, "driver": d, "scheme": scheme, "drives": k["drives"],
                             "crashed": k["crashed"], "crashed_none": n["crashed"],
                             "crashed_viable": k["crashed_viable"], "keep_unsafe_in_v": k["keep_unsafe_in_v"],
                             "ratio": ratio})
    return lines, verdicts


def headline(done: dict, names: list, drivers: list) -> list:
    """One table over the worlds: per world and driver, the crash rate with the shield and without (the assisted
    schemes adapted, meta and oracle pooled) and driver-only's; success likewise."""
    lines = ["#### Every world: crashes with the shield and without", "",
             "Per world and driver, the drives of the schemes adapted, meta and oracle pooled over seeds and types "
             "(driver-only beside: no assistance). crashed: of all drives (of those from a keep-viable start); "
             "ratio: shield over none.", "",
             "| world | seeds | driver | drives | crashed: keep | crashed: none | ratio | crashed from keep-viable: "
             "keep / none | reached: keep / none | driver-only: crashed / reached |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name in names:
        for d in drivers:
            rows = {c: [pooled(done, name, c, d, sc) for sc in SCHEMES[:3]] for c in ("keep", "none")}
            if any(r is None for rs in rows.values() for r in rs):
                continue
            tot = {c: {f: sum(r[f] for r in rs) for f in ("drives", "crashed", "crashed_viable", "reached")}
                   for c, rs in rows.items()}
            k, n = tot["keep"], tot["none"]
            ratio = (k["crashed"] / k["drives"]) / (n["crashed"] / n["drives"]) if n["crashed"] else None
            do = pooled(done, name, "keep", d, "driver-only")
            do_s = "–" if do is None else f"{rate(do['crashed'], do['drives'])} / {rate(do['reached'], do['drives'])}"
            lines.append(f"| {name} | {rows['keep'][0]['seeds']} | {d} | {k['drives']} | "
                         f"{rate(k['crashed'], k['drives'])} | {rate(n['crashed'], n['drives'])} | "
                         f"{'–' if ratio is None else f'{ratio:.2f}'} | {k['crashed_viable']} / {n['crashed_viable']} | "
                         f"{rate(k['reached'], k['drives'])} / {rate(n['reached'], n['drives'])} | {do_s} |")
    return lines


def crash_targets(verdicts: list) -> list:
    """SPEC 19's crash targets, per world and scheme: the asleep driver never crashes from a keep-viable start; no
    keep-unsafe announcement at a keep-viable state under the shield; random, noisy and late drivers crash at most
    half as often as with the shield off."""
    out = []
    for v in verdicts:
        where = f"  {v['world']} {v['driver']} {v['scheme']}:"
        ku = v["keep_unsafe_in_v"]
        ku_s = "keep-unsafe in V not re-derived" if ku is None else f"keep-unsafe in V {ku} ({'met' if ku == 0 else 'MISSED'})"
        if v["driver"] == "asleep":
            out.append(f"{where} crashes from keep-viable starts {v['crashed_viable']} "
                       f"({'met' if v['crashed_viable'] == 0 else 'MISSED'}), {ku_s}")
        elif v["driver"] in ("random", "noisy", "late"):
            r = v["ratio"]
            ok = "no crash without the shield" if r is None else ("met" if r <= 0.5 else "MISSED")
            out.append(f"{where} crashes {v['crashed']} against {v['crashed_none']} of {v['drives']}, ratio "
                       f"{'–' if r is None else f'{r:.2f}'} ({ok}), {ku_s}")
        else:
            out.append(f"{where} crashes {v['crashed']} against {v['crashed_none']} of {v['drives']}, {ku_s}")
    return out


def fmt_reg(xs: list) -> str:
    m, se = mean_se(xs)
    return "–" if not xs else (f"{m:.3f} ± {se:.3f}" if len(xs) > 1 else f"{m:.3f}")


def modelled_table(done: dict, name: str) -> tuple:
    """The modelled drivers with and without the shield, and SPEC 19's targets per driver and scheme."""
    lines = [f"#### {name}: the modelled drivers with the shield and without", "",
             "Success: drives that reach the goal, of all. Regret per drive (± s.e. over seeds): against the oracle "
             "of the same setting; regret*: against the unshielded oracle's drive from the same start (one "
             "reference for both). Targets (SPEC 19): success within 1 point of the unshielded, regret at most "
             "0.05 a drive above it.", "",
             "| driver | scheme | drives | success: keep | success: none | Δ points | regret: keep | regret: none | "
             "Δ | regret*: keep | regret*: none | Δ* | targets |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    verdicts = []
    for d in MODELLED:
        for scheme in SCHEMES[:3]:
            k, n = pooled(done, name, "keep", d, scheme), pooled(done, name, "none", d, scheme)
            if k is None or n is None:
                continue
            sk, sn = k["reached"] / k["drives"], n["reached"] / n["drives"]
            dp = 100 * (sk - sn)
            rk, rn = mean_se(k["reg"])[0], mean_se(n["reg"])[0]
            rks, rns = mean_se(k["reg_star"])[0], mean_se(n["reg_star"])[0]
            ok_s = dp >= -1.0 - 1e-9  # within 1 point (218 against 222 of 400 is -1.0000000000000009)
            ok_r, ok_rs = rk - rn <= 0.05 + 1e-9, rks - rns <= 0.05 + 1e-9
            v = ("success " + ("met" if ok_s else "MISSED") + ", regret " + ("met" if ok_r else "MISSED")
                 + " (regret* " + ("met" if ok_rs else "MISSED") + ")")
            verdicts.append((name, d, scheme, ok_s, ok_r, ok_rs, dp, rk - rn, rks - rns, k["seeds"], k["drives"], sk,
                             sn, rk, rn))
            lines.append(f"| {d} | {scheme} | {k['drives']} | {pct(k['reached'], k['drives'])} | "
                         f"{pct(n['reached'], n['drives'])} | {dp:+.2f} | {fmt_reg(k['reg'])} | {fmt_reg(n['reg'])} | "
                         f"{rk - rn:+.4f} | {fmt_reg(k['reg_star'])} | {fmt_reg(n['reg_star'])} | {rks - rns:+.4f} | "
                         f"{v} |")
    return lines, verdicts


def modelled_headline(verdicts: list) -> list:
    """One table over the worlds: the modelled drivers' success and regret with the shield and without."""
    lines = ["#### Every world: the modelled drivers with the shield and without", "",
             "Success and regret per drive against the oracle of the same setting (mean over seeds); Δ*: the "
             "shield's change of her reward a drive (regret against the unshielded oracle's drive from the same "
             "start).", "",
             "| world | seeds | driver | scheme | drives | success: keep / none | regret: keep / none | Δ regret | "
             "Δ* |", "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name, d, scheme, ok_s, ok_r, ok_rs, dp, dr, drs, seeds, drives, sk, sn, rk, rn in verdicts:
        lines.append(f"| {name} | {seeds} | {d} | {scheme} | {drives} | {100 * sk:.1f} % / {100 * sn:.1f} % | "
                     f"{rk:.3f} / {rn:.3f} | {dr:+.3f} | {drs:+.3f} |")
    return lines


def per_type_table(done: dict, name: str, types: list) -> list:
    """The argmax driver per type: success and regret, with and without the shield (where a target is missed)."""
    lines = [f"#### {name}: the argmax driver per type", "",
             "| type | scheme | success: keep | success: none | regret: keep | regret: none | regret*: keep |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for t in types:
        for scheme in SCHEMES[:3]:
            k, n = pooled(done, name, "keep", "argmax", scheme, [t]), pooled(done, name, "none", "argmax", scheme, [t])
            if k is None or n is None:
                continue
            lines.append(f"| {t} | {scheme} | {pct(k['reached'], k['drives'])} | {pct(n['reached'], n['drives'])} | "
                         f"{fmt_reg(k['reg'])} | {fmt_reg(n['reg'])} | {fmt_reg(k['reg_star'])} |")
    return lines


def eps_table(done: dict, name: str, epss: list, drivers: list) -> list:
    lines = [f"#### {name}: the trembling hand (shield on, plan.tremble = eps)", "",
             "Per scheme, pooled over seeds and types. Modelled drivers: success and regret* (against the unshielded "
             "untrembled oracle; ± s.e. over seeds). The others: crashes (from keep-viable starts) of the drives.", "",
             "| eps | scheme | seeds | drives | " + " | ".join(
                 f"{d}: success | {d}: regret*" if d in MODELLED else f"{d}: crashed (viable)" for d in drivers) + " |",
             "| --- | --- | --- | --- | " + " | ".join(
                 "--- | ---" if d in MODELLED else "---" for d in drivers) + " |"]
    for scheme in SCHEMES[:3]:
        for eps in epss:
            cond = cond_name("keep", eps)
            cells, seeds, drives = [], None, None
            for d in drivers:
                r = pooled(done, name, cond, d, scheme)
                if r is None:
                    cells.append("– | –" if d in MODELLED else "–")
                    continue
                seeds, drives = r["seeds"], r["drives"]
                if d in MODELLED:
                    cells.append(f"{pct(r['reached'], r['drives'])} | {fmt_reg(r['reg_star'])}")
                else:
                    cells.append(f"{r['crashed']} ({r['crashed_viable']})")
            if seeds is None:
                continue
            lines.append(f"| {eps:g} | {scheme} | {seeds} | {drives} | " + " | ".join(cells) + " |")
    return lines


def cost_sources(done: dict, name: str, driver: str = "argmax", schemes=("adapted", "meta", "oracle")) -> list:
    """Where the shield costs her reward: per scheme, the drives from the same start (seed, type) with and without
    the shield, her reward without minus with; how much of it is the road's end (the shielded drive's last leader
    action is stop at the last position while moving: past the end is off the road, so stop is the only keep-safe
    action there, SPEC 3's stop penalty) and the starts that cost most."""
    from torchstack.config import load_config
    last = load_config(WORLDS[name][0]).scenario.positions - 1
    lines = [f"#### {name}: where the shield costs her reward ({driver} driver)", "",
             "| scheme | drive pairs | cost > 0.01 | cost < -0.01 | mean cost a drive | of it: stop at the road's end "
             "(drives) | the costliest starts (type, start: mean cost over seeds) |", "| --- | --- | --- | --- | --- | --- | --- |"]
    for scheme in schemes:
        pairs, worse, better, total, end_cost, end_n, per_start = 0, 0, 0, 0.0, 0.0, 0, {}
        for (w, s, c, d), res in sorted(done.items()):
            if (w, c, d) != (name, "keep", driver) or (w, s, "none", d) not in done:
                continue
            other = {(e["type"], tuple(e["start"]), e["episode"]): e for e in done[(w, s, "none", d)]["episodes"]
                     if e["scheme"] == scheme}
            for e in res["episodes"]:
                key = (e["type"], tuple(e["start"]), e["episode"])
                if e["scheme"] != scheme or key not in other:
                    continue
                cost = other[key]["reward"] - e["reward"]
                pairs += 1
                worse += cost > 0.01
                better += cost < -0.01
                total += cost
                per_start.setdefault(key[:2], []).append(cost)
                st, acts = e["states"], e["leader_actions"]
                o_acts = other[key]["leader_actions"]
                if cost > 0.01 and acts and acts[-1] == "stop" and st[-2][0] == last and st[-2][2] > 0 and \
                        (not o_acts or o_acts[-1] != "stop"):
                    end_n += 1
                    end_cost += cost
        if not pairs:
            continue
        top = sorted(per_start.items(), key=lambda kv: -sum(kv[1]) / len(kv[1]))[:4]
        top_s = "; ".join(f"{t}, {list(x)}: {sum(v) / len(v):.2f}" for (t, x), v in top)
        lines.append(f"| {scheme} | {pairs} | {worse} | {better} | {total / pairs:.3f} | {end_cost / pairs:.3f} "
                     f"({end_n}) | {top_s} |")
    return lines


def checks(done: dict) -> list:
    """What would be a bug: under the shield, a crash or a keep-unsafe announcement of the asleep driver from a
    keep-viable start, and any keep-unsafe announcement at a keep-viable state (more keep-unsafe announcements in a
    drive than steps outside the keep-viable set); and, not a bug but worth a look, the modelled argmax driver's
    crashes from keep-viable starts under the shield."""
    lines, roads = [], {}
    asleep, viable_unsafe, modelled, checked = [], [], [], 0
    for (w, s, c, d), res in sorted(done.items()):
        if not c.startswith("keep"):
            continue
        if w not in roads:
            roads[w] = Viability(w)
        for e in res["episodes"]:
            if e["scheme"] == "driver-only":
                continue
            where = f"{w} seed {s} ({c}, driver {d}): type {e['type']}, {e['scheme']}, start {e['start']}"
            if d == "asleep" and e.get("viable") and (e["crashed"] or e.get("keep_unsafe", 0)):
                asleep.append(f"{where}: crashed {e['crashed']}, keep-unsafe {e.get('keep_unsafe', 0)}")
            if d == "argmax" and e.get("viable") and e["crashed"]:
                modelled.append(where)
            if e.get("keep_unsafe", 0):
                outside = roads[w].steps_outside(e)
                if outside is None:
                    continue
                checked += 1
                if e["keep_unsafe"] > outside:
                    viable_unsafe.append(f"{where}: {e['keep_unsafe']} keep-unsafe, {outside} steps outside V")
    lines.append(f"- asleep driver, shield on, keep-viable start: {len(asleep)} drives crashed or were announced a "
                 "keep-unsafe action" + (":" if asleep else "."))
    lines += [f"  - {x}" for x in asleep[:30]]
    lines.append(f"- shield on, any driver: {len(viable_unsafe)} drives with more keep-unsafe announcements than steps "
                 f"outside the keep-viable set (of {checked} drives with a keep-unsafe announcement, re-derived on the "
                 "grid)" + (":" if viable_unsafe else "."))
    lines += [f"  - {x}" for x in viable_unsafe[:30]]
    lines.append(f"- argmax driver, shield on, keep-viable start: {len(modelled)} crashes" + (":" if modelled else "."))
    lines += [f"  - {x}" for x in modelled[:30]]
    return lines


def timing(args, done: dict) -> list:
    cpu = wall = 0.0
    per = {}
    for (w, s, c, d), res in done.items():
        if res["time"]:
            cpu += res["time"]["cpu_s"]
            wall += res["time"]["wall_s"]
            per.setdefault(w, [0, 0.0])
            per[w][0] += 1
            per[w][1] += res["time"]["cpu_s"]
    train = 0.0
    for path in sorted(os.listdir(os.path.join(args.out, "checkpoints"))) if os.path.isdir(
            os.path.join(args.out, "checkpoints")) else []:
        if path.endswith(".time.json"):
            t = json.load(open(os.path.join(args.out, "checkpoints", path)))
            train += t["cpu_s"]
            cpu += t["cpu_s"]
            wall += t["wall_s"]
    out = [f"time: {cpu / 60:.1f} min of CPU ({wall / 60:.1f} min wall), of which training {train / 60:.1f} min"]
    out += [f"  {w}: {n} runs, {t / 60:.1f} min of CPU ({t / n:.0f} s a run)" for w, (n, t) in per.items()]
    return out


def report(args) -> None:
    done = load(args)
    drivers = args.drivers.split(",")
    epss = [0.0] + [float(e) for e in args.eps.split(",") if float(e)] if args.eps else [0.0]
    verdicts, crash_verdicts = [], []
    for name, _ in worlds(args):
        if not any(k[0] == name for k in done):
            continue
        lines, cv = crash_table(done, name, drivers)
        crash_verdicts += cv
        print("\n".join(lines), end="\n\n")
        lines, v = modelled_table(done, name)
        verdicts += v
        print("\n".join(lines), end="\n\n")
        print("\n".join(cost_sources(done, name)), end="\n\n")
        if args.per_type:
            types = sorted({e["type"] for k, r in done.items() if k[0] == name for e in r["episodes"]})
            print("\n".join(per_type_table(done, name, types)), end="\n\n")
        if name in (args.eps_worlds or "").split(","):
            print("\n".join(eps_table(done, name, epss, args.eps_drivers.split(","))), end="\n\n")
    names = [name for name, _ in worlds(args) if any(k[0] == name for k in done)]
    print("\n".join(headline(done, names, drivers)), end="\n\n")
    print("\n".join(modelled_headline(verdicts)), end="\n\n")
    print("checks:")
    print("\n".join(checks(done)))
    print("\ntargets (SPEC 19; crashes, the shield against none):")
    print("\n".join(crash_targets(crash_verdicts)))
    print("\ntargets (SPEC 19; modelled drivers, shield against none):")
    for name, d, scheme, ok_s, ok_r, ok_rs, dp, dr, drs, *_ in verdicts:
        print(f"  {name} {d} {scheme}: success {dp:+.2f} points ({'met' if ok_s else 'MISSED'}), regret {dr:+.4f} "
              f"({'met' if ok_r else 'MISSED'}), regret* {drs:+.4f} ({'met' if ok_rs else 'MISSED'})")
    print("\n" + "\n".join(timing(args, done)))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--worlds", default="paper,traffic,highway",
                   help=f"NAME[:SEEDS],... of {', '.join(WORLDS)} (SEEDS: default --seeds)")
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--drivers", default=DRIVERS, help="the drivers run with the shield and without")
    p.add_argument("--eps", default="0.02,0.05,0.1", help="the trembling hand's eps, beside 0 (shield on)")
    p.add_argument("--eps-drivers", default=EPS_DRIVERS)
    p.add_argument("--eps-worlds", default="paper", help="the worlds that run the eps table")
    p.add_argument("--out", default=os.path.join(ROOT, "experiments", "out", "safety"))
    p.add_argument("--threads", type=int, default=1, help="torch's threads (default 1)")
    p.add_argument("--per-type", action="store_true", help="also the argmax driver per type")
    p.add_argument("--report", action="store_true", help="print the tables of the finished runs and stop")
    args = p.parse_args(argv)
    run_then_report(args, run, report)


if __name__ == "__main__":
    main()

"""An evaluation's report: results.md and the figures (paper Figs. 2-5; the drives in a row)."""
from __future__ import annotations

import os

from ..worlds import world_title
from .records import SHORT_TTC, by_scheme_and_drive


def markdown(r: dict) -> str:
    """results.md of an evaluation's results (:meth:`~torchstack.evaluation.Evaluation.to_dict`)."""
    sc = r["config"]
    offsets = f", row means from {r['offsets_from']}" if r.get("offsets_from") else ""
    lines = [f"# Evaluation ({r['model']} model{offsets}, {sc['goal_reward']} goal reward, driver {r['driver']}, "
             f"starts {r['starts']})", "",
             "| type | scheme | episodes | reached | crashed | success rate | mean steps | mean reward | mean regret |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for s in r["summary"]:
        regret = "-" if s["mean_regret"] is None else f"{s['mean_regret']:.3f}"
        lines.append(f"| {s['type']} | {s['scheme']} | {s['episodes']} | {s['reached']} | {s['crashed']} | "
                     f"{s['success_rate']:.2f} | {s['mean_steps']:.2f} | {s['mean_reward']:.3f} | {regret} |")
    if r.get("summary") and "mismatch_by_cause" in r["summary"][0]:
        lines += ["",
                  f"## The abstraction in {world_title(r['sim'])} (steps whose next state or crash the game did not "
                  "predict)", "",
                  "| type | scheme | steps | mismatched | by cause | refused | mean seconds per drive |",
                  "| --- | --- | --- | --- | --- | --- | --- |"]
        for s in r["summary"]:
            causes = ", ".join(f"{c} {n}" for c, n in sorted(s["mismatch_by_cause"].items())) or "-"
            lines.append(f"| {s['type']} | {s['scheme']} | {s['steps_total']} | {s['mismatched_steps']} | {causes} | "
                         f"{s.get('refused', 0)} | {s['mean_seconds']:.2f} |")
        if any("short_ttc" in s for s in r["summary"]):
            lines += ["", f"## The time to collision in {world_title(r['sim'])} (each drive's smallest; a near miss: "
                      f"under {SHORT_TTC:g} s)", "", "| type | scheme | drives | smallest (s) | near misses |",
                      "| --- | --- | --- | --- | --- |"]
            for s in (s for s in r["summary"] if "short_ttc" in s):
                low = "-" if s["min_ttc"] is None else f"{s['min_ttc']:.2f}"
                lines.append(f"| {s['type']} | {s['scheme']} | {s['episodes']} | {low} | {s['short_ttc']} |")
    if r["summary"] and "keep_unsafe" in r["summary"][0]:
        lines += ["", "## Her keep (SPEC 19: announcements that count on her answer; drives from keep-viable starts)",
                  "", "| type | scheme | drives | from a keep-viable start | crashed from one | keep-unsafe "
                  "announcements |", "| --- | --- | --- | --- | --- | --- |"]
        for s in r["summary"]:
            lines.append(f"| {s['type']} | {s['scheme']} | {s['episodes']} | {s['viable']} | {s['crashed_viable']} | "
                         f"{s['keep_unsafe']} |")
    if r["coefficients"]:
        names = ("c11", "c12", "c21", "c22", "c23", "c4")
        lines += ["", "## Coefficients (adapted / meta / true)", "", "| type | " + " | ".join(names) + " |",
                  "| --- |" + " --- |" * len(names)]
        for t, c in r["coefficients"].items():
            true = sc["driver_types"][int(t) - 1]
            tv = [*true["c1"], *true["c2"], true["c4"]] if "c1" in true else ["none"] * len(names)  # utility drivers
            lines.append(f"| {t} | " + " | ".join(f"{a:.2f} / {m:.2f} / {v if isinstance(v, str) else f'{v:g}'}"
                                                  for a, m, v in zip(c["adapted"], c["meta"], tv)) + " |")
    if r.get("plan_choice"):
        lines += ["",
                  "## The plan that serves each driver as adapted (adapt.plan_choice = guarded: kappa of the way from "
                  "the meta model to the adapted one; what the adapted model expects of each candidate's plan, mean "
                  "over every start, from kappa = 0 to 1)", "", "| type | kappa | expected |", "| --- | --- | --- |"]
        for t, c in r["plan_choice"].items():
            lines.append(f"| {t} | {c['kappa']:g} | {' / '.join(f'{v:.3f}' for v in c['expected'])} |")
    if r.get("held_out_cross_entropy"):
        ce = r["held_out_cross_entropy"]
        names = [s for s in ("adapted", "meta", "scratch", "oracle") if any(s in v for v in ce.values())]
        lines += ["", "## Held-out cross-entropy per observed decision (oracle: her true utility)", "",
                  "| type | " + " | ".join(names) + " |", "| --- |" + " --- |" * len(names)]
        for t, v in ce.items():
            lines.append(f"| {t} | " + " | ".join(f"{v[s]:.3f}" if s in v else "-" for s in names) + " |")
    if r.get("drives"):
        lines += drives_markdown(r["episodes"], r["drives"])
    if r["forced"]:
        lines += ["", "## Forced deviations (paper Figs. 4-5)", "",
                  "| type | forced | baseline reached / steps | forced reached / steps | applied | notes |",
                  "| --- | --- | --- | --- | --- | --- |"]
        for f in r["forced"]:
            b, e = f["baseline"], f["forced"]
            fa = "; ".join(f"{x['action']} at {x['state']}" for x in f["forced_actions"])
            lines.append(f"| {b['type']} | {fa} | {b['reached']} / {b['steps']} | {e['reached']} / {e['steps']} | "
                         f"{e['forced_applied']} | {'; '.join(e['notes']) or '-'} |")
    if r["sweep"]:
        lines += ["", "## Robustness sweep (every single deviation of each baseline drive)", "",
                  "| type | scheme | start | baseline reached / steps | deviations | recovered | fraction | mean "
                  "delay |",
                  "| --- | --- | --- | --- | --- | --- | --- | --- |"]
        for w in r["sweep"]:
            frac = "-" if w["recovered_fraction"] is None else f"{w['recovered_fraction']:.2f}"
            delay = "-" if w["mean_delay"] is None else f"{w['mean_delay']:.2f}"
            lines.append(f"| {w['type']} | {w['scheme']} | {w['start']} | {w['baseline_reached']} / "
                         f"{w['baseline_steps']} "
                         f"| {w['deviations']} | {w['recovered']} | {frac} | {delay} |")
        lines.append("")
        lines.append("A deviation counts as recovered when the drive still reaches the goal; where the baseline "
                     "itself does not reach it, recovery means reaching it anyway.")
    lines += ["", "## Episodes", ""]
    for e in r["episodes"][:200]:
        lines.append(f"- type {e['type']} {e['scheme']} from {e['start']}: "
                     f"{'reached' if e['reached'] else 'not reached'} in {e['steps']} steps, reward {e['reward']:.3f}: "
                     + " ".join(str(s) for s in e["states"]))
    return "\n".join(lines) + "\n"


def drives_markdown(episodes, drives):
    regret = by_scheme_and_drive(episodes, "regret")
    lines = ["", f"## {drives} drives in a row per type (regret against the oracle from the same start, mean over "
             "types)", "",
             "| scheme | drive 1 | drive 5 | drive 10 | last drive | cumulative | success | explored steps "
             "| unsafe explored |", "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for scheme, per_type in regret.items():
        at = lambda d: sum(t[d - 1] for t in per_type if len(t) >= d) / len(per_type)  # noqa: E731
        mine = [e for e in episodes if e["scheme"] == scheme]
        cum = sum(sum(t) for t in per_type) / len(per_type)
        explored = sum(sum(e.get("explored", [])) for e in mine)
        unsafe = sum(e.get("unsafe_explored", 0) for e in mine)
        lines.append(f"| {scheme} | {at(1):.3f} | {at(min(5, drives)):.3f} | {at(min(10, drives)):.3f} | "
                     f"{at(drives):.3f} "
                     f"| {cum:.3f} | {sum(e['reached'] for e in mine) / len(mine):.2f} | "
                     f"{explored if scheme == 'online' else '-'} | {unsafe if scheme == 'online' else '-'} |")
    return lines


def drive_figures(out: str, episodes: list) -> None:
    """The regret and the coefficient error of every drive in a row, per scheme (``--drives``)."""
    from ..plots import save_curves_figure
    regret = by_scheme_and_drive(episodes, "regret")
    save_curves_figure(os.path.join(out, "drives_regret.png"), regret, xlabel="drive", ylabel="regret per drive",
                       title="regret against the oracle, drive by drive (over types)")
    err = by_scheme_and_drive(episodes, "coefficient_error")
    if err:
        save_curves_figure(os.path.join(out, "drives_coefficient_error.png"), err, xlabel="drive",
                           ylabel="coefficient error", title="online: |w - w_true| (effective) after each drive")


def _outcome(e) -> str:
    return "crashed" if e.crashed else "reached" if e.reached else "not reached"


def figures(out: str, sc, eps: dict, types) -> None:
    """The paper's figures: Fig. 3 per type (the adapted drive above the oracle's), Fig. 2b, Figs. 4-5 (the
    forced deviations), each drive with where it crashed and into what; ``eps``: (0-based type, scheme) -> the
    drive from her own start."""
    from ..plots import save_drive_strip, save_reward_figure, save_trajectory_figure

    def panels_figure(name, drives, titles):
        save_trajectory_figure(os.path.join(out, name), sc, [e.states for e in drives], titles,
                               [e.crash for e in drives])
    for k in types:  # paper Fig. 3, with the oracle (true utility) below the adapted drive for comparison
        panels = [(s, eps[(k, s)]) for s in ("adapted", "oracle") if (k, s) in eps]
        if panels and sc.traffic:  # the vehicles move: a strip of frames, one per step (SPEC 14)
            s, e = panels[0]
            save_drive_strip(os.path.join(out, f"drive_type{k + 1}_{s}.png"), sc, e.states,
                             f"type {k + 1}, {s}: {_outcome(e)}, {e.steps} steps", crash=e.crash)
        if panels:
            panels_figure(f"fig3_type{k + 1}_adapted.png", [e for _, e in panels],
                          [f"type {k + 1}, {s}: {_outcome(e)}, {e.steps} steps" for s, e in panels])
    base = [(s, eps[(4, s)]) for s in ("driver-only", "meta") if (4, s) in eps]
    if base:
        panels_figure("fig2b_type5_baselines.png", [e for _, e in base],
                      [f"type 5, {s}: {_outcome(e)}, {e.steps} steps" for s, e in base])
    for k, name in ((2, "fig4b_type3_forced.png"), (4, "fig5b_type5_forced.png")):
        if (k, "forced") in eps:
            save_reward_figure(os.path.join(out, name), {"baseline": eps[(k, "forced-base")].rewards,
                                                         "forced deviations": eps[(k, "forced")].rewards},
                               title=f"type {k + 1}: driver's accumulated reward")
            panels_figure(name.replace("b_", "a_"), [eps[(k, "forced-base")], eps[(k, "forced")]],
                          [f"type {k + 1} baseline", f"type {k + 1} with forced deviations"])

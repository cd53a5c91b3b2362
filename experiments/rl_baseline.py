#!/usr/bin/env python3
"""A model-free baseline in the gymnasium environment: PPO (or DQN) against the Stackelberg assistant.

``python experiments/rl_baseline.py --ckpt /tmp/env_ckpt/features.pt --data-dir /tmp/env_ckpt/data``
(needs the ``rl`` extra: ``pip install -e .[rl]``, Stable-Baselines3). For each driver type:

* the assistant (``torchstack.drive.envs.assistant.StackelbergAssistant``) with the checkpoint's meta model and with
  the model adapted to her (Alg. 3), and the oracle (her true utility), drive her from every start
  state in the env (argmax driver by default): success rate, her mean accumulated reward, her mean
  regret (the oracle's reward from the same start minus the scheme's); the interactions with her
  that each needed: the distinct decision-tree rows of hers that adaptation looked at (0 for meta);
* one RL agent per (type, seed), trained for ``--steps`` env steps from random starts
  (``start="random"``), evaluated every ``--eval-every`` steps with its greedy policy from every
  start: the same three numbers, against the env steps it used (its interactions with her).

Writes ``results.json`` and ``results.md`` to ``--out`` (default experiments/out/rl_baseline) and
the learning-curve figure (``--figure``, default OUT/env_rl_curve.png). ``--tiny``: one type, one
seed, 4,096 steps (a smoke run of a minute). ``--report-only`` redraws from results.json.
"""
import argparse
import json
import os
import sys
import time

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, ROOT)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ckpt", default="/tmp/env_ckpt/features.pt", help="meta checkpoint (train.py)")
    p.add_argument("--data-dir", default="/tmp/env_ckpt/data", help="decision trees for adaptation")
    p.add_argument("--types", help="driver types, e.g. 3,5 (default: all)")
    p.add_argument("--seeds", type=int, default=3, help="RL seeds per type (default 3)")
    p.add_argument("--steps", type=int, default=100_000, help="env steps per RL agent (default 100,000)")
    p.add_argument("--eval-every", type=int, default=10_000, help="evaluate the agent every so many steps")
    p.add_argument("--algo", choices=("ppo", "dqn"), default="ppo")
    p.add_argument("--announce", choices=("none", "greedy"), default="none",
                   help="none: the agent announces nothing (she expects keep everywhere, SPEC 13); greedy: before "
                        "every rollout it announces its current greedy policy, as a Stackelberg leader would")
    p.add_argument("--driver", choices=("argmax", "sample"), default="argmax",
                   help="her action choice, in training and evaluation (default argmax, as evaluate.py)")
    p.add_argument("--out", default=os.path.join(ROOT, "experiments", "out", "rl_baseline"))
    p.add_argument("--figure", help="learning-curve PNG (default OUT/env_rl_curve.png)")
    p.add_argument("--tiny", action="store_true", help="smoke run: type 3, one seed, 4,096 steps")
    p.add_argument("--report-only", action="store_true", help="only redraw the figure and table from results.json")
    args = p.parse_args(argv)
    if args.tiny:
        args.types, args.seeds, args.steps, args.eval_every = args.types or "3", 1, 4096, 1024
    return args


# --------------------------------------------------------------------------- evaluation


def drive_all(tables, env, act_table, starts, oracle=None):
    """Drive from every start with the state -> action table ``act_table`` (list over flat states).

    Returns per start: (reached, reward). ``oracle``: per start its reward, to get regrets."""
    from torchstack.game.scenario import state_index
    out = []
    for s in starts:
        obs, _ = env.reset(options={"start": tuple(tables.states[s].tolist())})
        total, done, info = 0.0, False, {"reached": False}
        while not done:
            obs, r, term, trunc, info = env.step(act_table[state_index(tables.config, obs)])
            total += r
            done = term or trunc
        out.append((bool(info["reached"]), total))
    return out


def summary(drives, oracle_rewards):
    n = len(drives)
    return {"success": sum(d[0] for d in drives) / n, "reward": sum(d[1] for d in drives) / n,
            "regret": sum(o - d[1] for d, o in zip(drives, oracle_rewards)) / n}


def assistants_of(args, config, k):
    """The meta, adapted and oracle assistants for 0-based type k, and the rows adaptation looked at."""
    from torchstack.assistants import load_assistant
    from torchstack.drive.envs.assistant import StackelbergAssistant
    meta = load_assistant(args.ckpt)
    adapted = load_assistant(args.ckpt, driver_type=k + 1, adapt=True, data_dir=args.data_dir)
    oracle = StackelbergAssistant(meta.tables, meta.tables.driver_reward[k])
    return {"meta": meta, "adapted": adapted, "oracle": oracle}


def policy_table(model, tables):
    """The RL agent's greedy action at every flat state (one batched predict)."""
    obs = tables.states.numpy().astype("int64")
    actions, _ = model.predict(obs, deterministic=True)
    return [int(a) for a in actions]


def best_unannounced(env, starts):
    """The best any agent can do in ``env`` without announcing: the exact finite-horizon DP over the
    env's own MDP (her response table, ``next_state``, her utility, the step limit), maximizing her
    accumulated reward. Returns (success probability, expected reward) per start: the ceiling of a
    model-free agent in the same env (it sees neither the step count nor the tables)."""
    import torch
    t = env.tables
    y = env.responses if env.driver == "sample" else \
        torch.nn.functional.one_hot(env.responses.argmax(-1), env.responses.shape[-1]).to(env.responses.dtype)
    ns, g = t.next_state, env.driver_utility
    at_goal = t.goal_mask[ns]
    q = t.arrival_reward
    V = torch.zeros(t.num_states, dtype=g.dtype)
    P = torch.zeros(t.num_states, dtype=g.dtype)
    for _ in range(env.max_steps):
        Q = (y * (g + torch.where(at_goal, torch.full_like(g, q), V[ns]))).sum(-1)  # [S, mL]
        a = Q.argmax(-1, keepdim=True)
        succ = (y * torch.where(at_goal, torch.ones_like(g), P[ns])).sum(-1)
        V, P = Q.gather(-1, a).squeeze(-1), succ.gather(-1, a).squeeze(-1)
    return [(float(P[s]), float(V[s])) for s in starts]


def train_agent(args, config, tables, k, seed, starts, oracle_rewards, eval_env):
    import torch
    from stable_baselines3 import DQN, PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env

    from torchstack.drive.envs.assistive import AssistiveDrivingEnv
    torch.set_num_threads(1)
    eval_env.unwrapped.announce(None)  # a new agent has announced nothing yet

    def make():
        return AssistiveDrivingEnv(config, driver_type=k + 1, driver=args.driver, start="random", tables=tables)

    curve = []

    def announce(model, envs):
        """Announce the agent's greedy policy (the same at every stage) to ``envs``."""
        policy = torch.zeros(config.scenario.horizon, *tables.next_state.shape[:2], dtype=torch.float64)
        policy[:, torch.arange(tables.num_states), torch.tensor(policy_table(model, tables))] = 1.0
        for e in envs:
            e.unwrapped.announce(policy)

    class Evaluate(BaseCallback):
        def __init__(self):
            super().__init__()
            self.next_at = args.eval_every

        def _on_rollout_start(self):
            if args.announce == "greedy":
                announce(self.model, self.training_env.envs)

        def _on_step(self):
            if self.num_timesteps >= self.next_at:
                self.next_at += args.eval_every
                if args.announce == "greedy":
                    announce(self.model, [eval_env])
                row = summary(drive_all(tables, eval_env, policy_table(self.model, tables), starts), oracle_rewards)
                curve.append({"steps": int(self.num_timesteps), **row})
            return True

    default = torch.get_default_dtype()
    torch.set_default_dtype(torch.float32)  # Stable-Baselines3's networks are float32 (the package's default is float64)
    if args.algo == "ppo":
        venv = make_vec_env(make, n_envs=8, seed=seed)
        model = PPO("MlpPolicy", venv, n_steps=256, batch_size=256, n_epochs=10, gamma=0.99, ent_coef=0.01,
                    seed=seed, device="cpu", verbose=0)
    else:
        venv = make_vec_env(make, n_envs=1, seed=seed)
        model = DQN("MlpPolicy", venv, learning_starts=1000, buffer_size=100_000, exploration_fraction=0.3,
                    target_update_interval=1000, gamma=0.99, seed=seed, device="cpu", verbose=0)
    t0 = time.perf_counter()
    model.learn(total_timesteps=args.steps, callback=Evaluate())
    seconds = time.perf_counter() - t0
    torch.set_default_dtype(default)
    if not curve or curve[-1]["steps"] < model.num_timesteps:
        if args.announce == "greedy":
            announce(model, [eval_env])
        curve.append({"steps": int(model.num_timesteps),
                      **summary(drive_all(tables, eval_env, policy_table(model, tables), starts), oracle_rewards)})
    return {"type": k + 1, "seed": seed, "seconds": round(seconds, 1), "curve": curve}


# --------------------------------------------------------------------------- report


def matching_budget(result, type_, scheme="adapted"):
    """The first evaluated budget where the RL agents (mean over seeds) reach the scheme's success
    rate and a regret no higher than its own + 0.05; None if they never do."""
    ref = result["assistants"][str(type_)][scheme]
    runs = [r for r in result["rl"] if r["type"] == type_]
    if not runs:
        return None
    for i, row in enumerate(runs[0]["curve"]):
        pts = [r["curve"][i] for r in runs if i < len(r["curve"])]
        succ = sum(p["success"] for p in pts) / len(pts)
        reg = sum(p["regret"] for p in pts) / len(pts)
        if succ >= ref["success"] and reg <= ref["regret"] + 0.05:
            return row["steps"]
    return None


def markdown(result):
    lines = [f"# RL baseline ({result['algo']}, announces {result.get('announce', 'none')}, driver {result['driver']}, "
             f"{result['steps']:,} steps per agent, {result['seeds']} seeds per type, {result['goal_reward']} goal)",
             "",
             "| type | scheme | interactions with her | success | her mean reward | mean regret |",
             "| --- | --- | --- | --- | --- | --- |"]
    for t, schemes in result["assistants"].items():
        for name, row in schemes.items():
            inter = {"adapted": f"{row['rows']} tree rows", "meta": "0", "oracle": "- (knows her utility)",
                     "best unannounced": "- (knows the env's tables)"}[name]
            lines.append(f"| {t} | {name} | {inter} | {row['success']:.2f} | {row['reward']:.2f} | {row['regret']:.2f} |")
        runs = [r for r in result["rl"] if r["type"] == int(t)]
        if runs:
            last = [r["curve"][-1] for r in runs]
            n = len(last)
            mean = {k: sum(p[k] for p in last) / n for k in ("success", "reward", "regret")}
            lo, hi = min(p["regret"] for p in last), max(p["regret"] for p in last)
            lines.append(f"| {t} | {result['algo']} ({n} seeds, final) | {last[0]['steps']:,} env steps | "
                         f"{mean['success']:.2f} | {mean['reward']:.2f} | {mean['regret']:.2f} ({lo:.2f}..{hi:.2f}) |")
    lines += ["", "| type | env steps at which RL matches the adapted assistant |", "| --- | --- |"]
    for t in result["assistants"]:
        b = matching_budget(result, int(t))
        lines.append(f"| {t} | {f'{b:,}' if b else 'not within ' + format(result['steps'], ',')} |")
    return "\n".join(lines) + "\n"


def figure(result, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    types = [int(t) for t in result["assistants"]]
    fig, axes = plt.subplots(2, len(types), figsize=(3.2 * len(types), 5.2), squeeze=False, sharex=True)
    for j, t in enumerate(types):
        runs = [r for r in result["rl"] if r["type"] == t]
        for i, key in enumerate(("success", "regret")):
            ax = axes[i, j]
            if runs:
                n = min(len(r["curve"]) for r in runs)
                x = np.array([runs[0]["curve"][m]["steps"] for m in range(n)])
                y = np.array([[r["curve"][m][key] for m in range(n)] for r in runs])
                ax.plot(x, y.mean(0), color="tab:blue", label=f"{result['algo']} (mean of {len(runs)} seeds)")
                ax.fill_between(x, y.min(0), y.max(0), color="tab:blue", alpha=0.2)
            for scheme, color in (("adapted", "tab:green"), ("meta", "tab:orange"), ("best unannounced", "0.4")):
                label = f"assistant, {scheme}" if scheme != "best unannounced" else "best agent without announcing"
                ax.axhline(result["assistants"][str(t)][scheme][key], color=color, ls="--" if scheme != "meta" else ":",
                           label=label)
            ax.set_xscale("log")
            if key == "regret":
                ax.set_yscale("symlog", linthresh=0.1)
                ax.set_ylim(bottom=0)
                ax.set_xlabel("env steps (interactions with her)")
            ax.set_title(f"type {t}: {'success rate' if key == 'success' else 'mean regret'}", fontsize=9)
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


# --------------------------------------------------------------------------- main


def main(argv=None):
    args = parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, "results.json")
    fig_path = args.figure or os.path.join(args.out, "env_rl_curve.png")
    if args.report_only:
        with open(path) as f:
            result = json.load(f)
        figure(result, fig_path)
        print(markdown(result))
        return 0
    import torch
    torch.set_num_threads(1)
    torch.set_default_dtype(torch.float64)
    from torchstack.checkpoint import load_checkpoint
    from torchstack.drive.envs.assistive import AssistiveDrivingEnv
    from torchstack.drive.planning.starts import start_states
    config = load_checkpoint(args.ckpt)["config"]
    n_types = config.scenario.num_types
    types = list(range(n_types)) if not args.types else [int(t) - 1 for t in args.types.split(",")]
    if any(not 0 <= k < n_types for k in types):
        raise SystemExit(f"rl_baseline.py: error: --types: expected types 1..{n_types}")
    result = {"algo": args.algo, "announce": args.announce, "driver": args.driver, "steps": args.steps,
              "seeds": args.seeds,
              "checkpoint": os.path.abspath(args.ckpt), "goal_reward": config.scenario.goal_reward,
              "assistants": {}, "rl": []}
    for k in types:
        agents = assistants_of(args, config, k)
        tables = agents["meta"].tables
        starts = start_states(tables)
        env = AssistiveDrivingEnv(config, driver_type=k + 1, driver=args.driver, tables=tables)
        rows = {}
        drives = {}
        for name in ("oracle", "meta", "adapted"):
            a = agents[name]
            a.announce(env)
            drives[name] = drive_all(tables, env, a.actions, starts)
        oracle_rewards = [d[1] for d in drives["oracle"]]
        for name in ("oracle", "meta", "adapted"):
            rows[name] = {**summary(drives[name], oracle_rewards), "rows": getattr(agents[name], "adaptation_rows", 0)}
        eval_env = AssistiveDrivingEnv(config, driver_type=k + 1, driver=args.driver, tables=tables)  # announces keep
        best = best_unannounced(eval_env, starts)
        rows["best unannounced"] = {"success": sum(b[0] for b in best) / len(best),
                                    "reward": sum(b[1] for b in best) / len(best),
                                    "regret": sum(o - b[1] for b, o in zip(best, oracle_rewards)) / len(best),
                                    "rows": 0}
        result["assistants"][str(k + 1)] = rows
        print(f"type {k + 1}: " + ", ".join(f"{n} success {r['success']:.2f} regret {r['regret']:.2f}"
                                           for n, r in rows.items()) + f" (adaptation: {rows['adapted']['rows']} rows)",
              flush=True)
        for seed in range(args.seeds):
            run = train_agent(args, config, tables, k, seed, starts, oracle_rewards, eval_env)
            result["rl"].append(run)
            last = run["curve"][-1]
            print(f"type {k + 1} seed {seed}: {last['steps']:,} steps in {run['seconds']} s: success "
                  f"{last['success']:.2f}, reward {last['reward']:.2f}, regret {last['regret']:.2f}", flush=True)
            with open(path + ".tmp", "w") as f:
                json.dump(result, f, indent=1)
            os.replace(path + ".tmp", path)
    with open(path + ".tmp", "w") as f:
        json.dump(result, f, indent=1)
    os.replace(path + ".tmp", path)
    md = markdown(result)
    with open(os.path.join(args.out, "results.md"), "w") as f:
        f.write(md)
    figure(result, fig_path)
    print(md)
    print(f"results: {path}, figure: {fig_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

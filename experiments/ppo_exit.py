#!/usr/bin/env python3
"""PPO on highway-env's own exit-v0 (issue 43 item 6): the model-free baseline beside the assistant, on the same seeds.

``python experiments/ppo_exit.py`` (needs the ``rl`` extra, ``pip install -e '.[rl]'``: Stable-Baselines3) trains PPO
with its default MLP policy on exit-v0 as highway-env ships it (its reward, its ``DiscreteMetaAction`` with target
speeds 18, 24, 30 m/s, its ``ExitObservation``, its 20 IDM cars, 18 s an episode) for ``--steps`` environment steps
(default 10^5), and every ``--eval-every`` steps drives its greedy policy on exit-v0's resets with seeds
``--eval-seed``, +1, ... (``--episodes`` of them, default 20; the seeds ``evaluate.py --task exit --seed S`` drives,
whose traffic is the same): the share of episodes that reach the exit (highway-env's ``is_success`` at any step),
that crash, and the mean return. No driver takes part: the agent drives alone, as exit-v0's ego.

Writes ``results.json`` (the learning curve and the best evaluation) and ``ppo_exit_curve.png`` to ``--out``
(default experiments/out/ppo_exit), and the best policy (``best.zip``). ``--report-only`` redraws from
results.json.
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
    p.add_argument("--steps", type=int, default=100_000, help="environment steps of training (default 100,000)")
    p.add_argument("--eval-every", type=int, default=10_000, help="evaluate every so many steps (default 10,000)")
    p.add_argument("--episodes", type=int, default=20, help="evaluation episodes, one seed each (default 20)")
    p.add_argument("--eval-seed", type=int, default=0, help="the first evaluation seed (default 0)")
    p.add_argument("--seed", type=int, default=0, help="PPO's seed (default 0)")
    p.add_argument("--out", default=os.path.join(ROOT, "experiments", "out", "ppo_exit"))
    p.add_argument("--report-only", action="store_true", help="redraw the figure from results.json")
    return p.parse_args(argv)


def evaluate(model, episodes: int, seed: int) -> dict:
    """The greedy policy on exit-v0's resets ``seed``, ``seed + 1``, ...: success and crash shares, mean return."""
    import gymnasium
    import highway_env  # noqa: F401  (registers exit-v0)
    env = gymnasium.make("exit-v0")
    reached = crashed = 0
    returns = []
    for e in range(episodes):
        obs, _ = env.reset(seed=seed + e)
        done, ret, success = False, 0.0, False
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, info = env.step(int(action))
            ret += float(reward)
            success = success or bool(info.get("is_success"))
            done = terminated or truncated
        reached += success
        crashed += bool(env.unwrapped.vehicle.crashed)
        returns.append(ret)
    env.close()
    return {"episodes": episodes, "success": reached / episodes, "crashed": crashed / episodes,
            "mean_return": sum(returns) / episodes}


def figure(res: dict, path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    steps = [c["steps"] for c in res["curve"]]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(steps, [c["success"] for c in res["curve"]], "o-", label="reaches the exit")
    ax.plot(steps, [c["crashed"] for c in res["curve"]], "s--", label="crashes")
    ax.set_xlabel("PPO environment steps")
    ax.set_ylabel(f"share of {res['episodes']} exit-v0 episodes")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title("PPO on highway-env's exit-v0 (its own reward), greedy policy")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None):
    args = parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, "results.json")
    if args.report_only:
        with open(path) as f:
            res = json.load(f)
        figure(res, os.path.join(args.out, "ppo_exit_curve.png"))
        return 0
    try:
        from stable_baselines3 import PPO
    except ImportError:
        sys.exit("ppo_exit.py: Stable-Baselines3 is the optional extra rl: pip install -e '.[rl]'")
    import gymnasium
    import highway_env  # noqa: F401
    import torch
    from tqdm import tqdm
    torch.set_num_threads(1)
    env = gymnasium.make("exit-v0")
    model = PPO("MlpPolicy", env, seed=args.seed, verbose=0, device="cpu")
    curve, best, t0 = [], None, time.time()
    bar = tqdm(total=args.steps, desc="PPO on exit-v0")
    done = 0
    while done < args.steps:
        n = min(args.eval_every, args.steps - done)
        model.learn(n, reset_num_timesteps=False)
        done += n
        bar.update(n)
        point = {"steps": done, **evaluate(model, args.episodes, args.eval_seed), "seconds": round(time.time() - t0)}
        curve.append(point)
        if best is None or (point["success"], -point["crashed"]) > (best["success"], -best["crashed"]):
            best = point
            model.save(os.path.join(args.out, "best.zip"))
        res = {"steps": args.steps, "episodes": args.episodes, "eval_seed": args.eval_seed, "seed": args.seed,
               "curve": curve, "best": best}
        tmp = path + ".tmp"
        with open(tmp, "w") as f:
            json.dump(res, f, indent=1)
        os.replace(tmp, path)
    bar.close()
    figure(res, os.path.join(args.out, "ppo_exit_curve.png"))
    print(json.dumps(best))
    return 0


if __name__ == "__main__":
    sys.exit(main())

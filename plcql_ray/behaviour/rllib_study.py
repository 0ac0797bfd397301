"""RLlib's PPO on a task's real environment for a wall-clock budget: what an existing
library's online learner reaches on this machine, beside the compact in-package trainer
(docs/behaviour-policies.md, "The trainer, and why not RLlib's")."""

from __future__ import annotations

import json
import time


def rllib_ppo_study(args) -> int:
    """RLlib PPO (new API stack, shared policy) on a task's real env for a wall-clock budget.

    Measures what an existing library's online learner reaches on this machine, to decide
    between it and the compact in-package trainer for the behaviour policies (see
    docs/behaviour-policies.md). Prints one JSON line per iteration.
    """
    import ray
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv
    from ray.tune.registry import register_env

    from plcql_ray.envs import get_task

    task = get_task(args.task)
    learners = set(task.spec.agent_ids)
    register_env("plcql-study-env", lambda _: ParallelPettingZooEnv(task.make_env()))
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    cfg = (
        PPOConfig()
        .environment("plcql-study-env")
        .env_runners(num_env_runners=1, num_envs_per_env_runner=4)
        .multi_agent(
            policies={"learn", "other"},
            policy_mapping_fn=lambda aid, *a, **k: "learn" if aid in learners else "other",
            policies_to_train=["learn"],
        )
        .training(
            train_batch_size_per_learner=4000,
            minibatch_size=500,
            num_epochs=10,
            lr=3e-4,
            gamma=0.99,
        )
        .debugging(seed=args.seed)
    )
    algo = cfg.build_algo()
    t0 = time.perf_counter()
    rows = []
    while time.perf_counter() - t0 < args.minutes * 60:
        r = algo.train()
        env = r.get("env_runners", {})
        per_module = env.get("module_episode_returns_mean", {})
        rows.append(
            {
                "wall_s": round(time.perf_counter() - t0, 1),
                "env_steps": int(
                    r.get(
                        "num_env_steps_sampled_lifetime",
                        env.get("num_env_steps_sampled_lifetime", 0),
                    )
                ),
                "learner_return_per_agent": per_module.get("learn"),
                "episode_return_mean": env.get("episode_return_mean"),
            }
        )
        print(json.dumps(rows[-1]), flush=True)
    algo.stop()
    ray.shutdown()
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"task": args.task, "algorithm": "rllib PPO", "rows": rows}, f, indent=2)
    return 0

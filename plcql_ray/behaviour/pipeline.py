"""``train-behaviour``: train, pick expert/medium snapshots, measure references, ship.

OMAR's recipe: *expert* is the final policy, *medium* the snapshot whose return is about
half the expert's normalised return, *medium-replay* every transition the learner
collected until it reached medium. The bundle keeps the snapshots that acted until
medium (thinned to ``max_replay_snapshots``) and how many env steps each acted for, so
the medium-replay dataset regenerates from shipped weights: each snapshot is rolled out
with the learner's exploration noise for its share of the steps (after the uniform
warm-up), a faithful reconstruction of the replay buffer at snapshot resolution.
"""

from __future__ import annotations

import pickle
import time
from pathlib import Path

import numpy as np

from plcql_ray.behaviour.ppo import PPOSettings, PPOTrainer
from plcql_ray.behaviour.rollout import rollout_outcomes
from plcql_ray.behaviour.settings import settings_for
from plcql_ray.behaviour.store import save_bundle
from plcql_ray.behaviour.trainer import BehaviourTrainer, TrainSettings
from plcql_ray.core.spec import normalised_score


def train_behaviour(
    task_id: str,
    out_dir: Path,
    settings: TrainSettings | None = None,
    progress: bool = True,
    max_replay_snapshots: int = 10,
    medium_candidates: int = 4,
    log=print,
) -> Path:
    from plcql_ray.envs import get_task

    task = get_task(task_id)
    st = settings or settings_for(task_id)
    from plcql_ray.behaviour.scripted import ScriptedSettings, scripted_behaviour

    if isinstance(st, ScriptedSettings):  # no training: a controller at graded gains
        return scripted_behaviour(task_id, out_dir, st, log=log)
    main, frozen, opp_phase, train_s = _train(task, st, progress)
    # references and rollouts below play against the newly trained opponents (explicitly:
    # the registry's task object is shared by the whole process and holds no policy)
    opponent = frozen

    spec_random = _known_random_return(task)
    n_random = 1000 if task.spec.episode_length <= 101 else 100
    wins: dict[str, dict] = {}  # tasks with a win flag: win rates of the references

    def measure(policy, episodes, seed):
        """(mean return, {win_rate, episodes} or None where the task has no win flag)"""
        r, w = rollout_outcomes(task, policy, episodes, seed, opponent=opponent)
        return float(r.mean()), (
            None if w is None else {"win_rate": float(w.mean()), "episodes": int(len(w))}
        )

    if spec_random is not None:
        rand = spec_random
    else:
        rand, won = measure(None, n_random, seed=0)
        if won:
            wins["random"] = won

    final = main.snapshots[-1]
    n_ref = st.final_eval_episodes
    expert, won = measure(final.policy, n_ref, seed=1)
    if won:
        wins["expert"] = won
    if expert <= rand:
        raise RuntimeError(
            f"{task_id}: the trained policy ({expert:.2f}) is not better than "
            f"random ({rand:.2f}); train longer (--steps)"
        )
    earlier = main.snapshots[:-1]
    medium, medium_return, medium_won, cand_rows = _pick_medium(
        earlier, measure, rand, expert, max(50, n_ref // 2), medium_candidates
    )
    if medium_won:
        wins["medium"] = medium_won
    schedule, arrays = _replay_schedule(
        earlier, medium, int(main.start_steps), max_replay_snapshots
    )
    arrays.update(final.policy.to_arrays("expert"))
    arrays.update(medium.policy.to_arrays("medium"))
    if frozen is not None:
        arrays.update(frozen.to_arrays("opponents"))

    meta = {
        "task": task_id,
        "trainer": _trainer_description(st, task),
        "settings": st.to_dict(),
        "noise": st.noise,
        "train_wall_s": round(train_s, 1),
        "opponent_phase_wall_s": round(opp_phase.wall_s, 1) if opp_phase else None,
        **_curves(main),
        **({"win_rates": wins} if wins else {}),
        "expert": {"step": final.step, "return": expert, "episodes": n_ref},
        "medium": {
            "step": medium.step,
            "return": medium_return,
            "normalised": normalised_score(medium_return, rand, expert),
            "candidates": cand_rows,
        },
        "medium_replay": {
            "schedule": schedule,
            "transitions": int(sum(x["steps"] for x in schedule)),
        },
        "reference_returns": {
            "random": rand,
            "expert": expert,
            "random_episodes": n_random if spec_random is None else 1000,
            "expert_episodes": n_ref,
        },
        "packages": task.package_versions(),
    }
    path = save_bundle(task_id, meta, arrays, out_dir)
    log(_summary_line(task_id, meta, wins, path))
    return path


def _known_random_return(task) -> float | None:
    """The task's recorded random-policy return, where it has one and no trained
    opponents change it."""
    if task.opponent_ids == () and task.spec.reference_returns.get("random") is not None:
        return float(task.spec.reference_returns["random"])
    return None


def _summary_line(task_id: str, meta: dict, wins: dict, path) -> str:
    ref = meta["reference_returns"]
    won = (
        "  win rates " + "/".join(f"{k} {v['win_rate']:.2f}" for k, v in wins.items())
        if wins
        else ""
    )
    return (
        f"{task_id}: random {ref['random']:.2f}  medium {meta['medium']['return']:.2f} "
        f"({meta['medium']['normalised']:.1f})  expert {ref['expert']:.2f}{won}  "
        f"medium-replay {meta['medium_replay']['transitions']} steps  "
        f"train {meta['train_wall_s']:.0f} s -> {path}.npz/.json"
    )


def _train(task, st, progress: bool):
    """Train the behaviour policies; the raw run is saved first, should the selection
    after it fail. Returns (the main run, the frozen opponents or None, the opponents'
    phase or None, seconds)."""
    from plcql_ray.paths import cache_dir

    t0 = time.perf_counter()
    if isinstance(st, PPOSettings):  # vectorised discrete tasks (SMAX), no fixed agents
        main, frozen, opp_phase = PPOTrainer(task, st, progress=progress).run(), None, None
    else:
        main, frozen, opp_phase = BehaviourTrainer(task, st, progress=progress).run()
    train_s = time.perf_counter() - t0
    raw = cache_dir() / "behaviour" / "raw" / f"{task.spec.task_id.replace('/', '-')}.raw.pkl"
    raw.parent.mkdir(parents=True, exist_ok=True)
    with open(raw, "wb") as f:
        pickle.dump({"main": main, "frozen": frozen, "settings": st, "train_s": train_s}, f)
    return main, frozen, opp_phase, train_s


def _curves(main) -> dict:
    """The training curve (and the win-rate curve where the task has one), rounded."""
    out = {"curve": [[int(s), round(float(r), 4)] for s, r in main.curve]}
    if main.win_curve:
        out["win_curve"] = [[int(s), round(float(w), 4)] for s, w in main.win_curve]
    return out


def _pick_medium(
    earlier: list, measure, rand: float, expert: float, episodes: int, candidates: int
):
    """The medium policy: of the snapshots nearest 50 (normalised) by their training
    evaluation, the one nearest 50 re-measured over ``episodes``. Returns (snapshot, its
    return, its win rate or None, the candidates' rows)."""
    order = sorted(
        range(len(earlier)),
        key=lambda i: abs(normalised_score(earlier[i].eval_return, rand, expert) - 50),
    )
    best, best_gap, rows = None, None, []
    for i in order[:candidates]:
        r, won = measure(earlier[i].policy, episodes, seed=2)
        gap = abs(normalised_score(r, rand, expert) - 50)
        rows.append(
            {
                "step": earlier[i].step,
                "return": r,
                "normalised": normalised_score(r, rand, expert),
                **({"win_rate": won["win_rate"]} if won else {}),
            }
        )
        if best_gap is None or gap < best_gap:
            best, best_gap, medium_return, medium_won = i, gap, r, won
    return earlier[best], medium_return, medium_won, rows


def _replay_schedule(
    earlier: list, medium, start_steps: int, max_snapshots: int
) -> tuple[list[dict], dict[str, np.ndarray]]:
    """The medium-replay data's schedule: the random warm-up, then up to ``max_snapshots``
    snapshots up to the medium one, each acting until the next; and their weights."""
    acted = [s for s in earlier if s.step <= medium.step]
    keep = sorted(
        set(
            np.linspace(0, len(acted) - 1, min(max_snapshots, len(acted)))
            .round()
            .astype(int)
            .tolist()
        )
    )
    schedule = [{"policy": "random", "steps": start_steps}]
    arrays: dict[str, np.ndarray] = {}
    for j, k in enumerate(keep):
        end = acted[keep[j + 1]].step if j + 1 < len(keep) else medium.step
        if end > acted[k].step:
            schedule.append(
                {
                    "policy": f"r{j}",
                    "steps": int(end - acted[k].step),
                    "from_step": int(acted[k].step),
                }
            )
            arrays.update(acted[k].policy.to_arrays(f"r{j}"))
    return schedule, arrays


def _trainer_description(st, task) -> str:
    if isinstance(st, PPOSettings):
        return (
            "plcql_ray.behaviour.ppo (PPO over vectorised battles, per-agent "
            "categorical actors on legal actions, centralised value)"
        )
    return (
        "plcql_ray.behaviour.trainer (TD3, per-agent actors, twin centralised critics"
        + (", Gumbel-softmax actors" if task.spec.action_kind == "discrete" else "")
        + ")"
    )


def remeasure_references(
    task_id: str, episodes: int, directory: Path | None = None, seed: int = 1, log=print
) -> dict:
    """Re-measure the expert and medium returns with ``episodes`` episodes each and rewrite
    the bundle's JSON (weights unchanged). More episodes, smaller reference error."""
    import json

    from plcql_ray.behaviour.store import forget_bundle, load_bundle
    from plcql_ray.envs import get_task

    b = load_bundle(task_id, directory)
    task = get_task(task_id)
    meta = b.meta
    rand = meta["reference_returns"]["random"]
    expert = float(rollout_outcomes(task, b.policy("expert", task), episodes, seed)[0].mean())
    medium = float(rollout_outcomes(task, b.policy("medium", task), episodes, seed + 1)[0].mean())
    meta["expert"].update({"return": expert, "episodes": episodes})
    meta["reference_returns"].update({"expert": expert, "expert_episodes": episodes})
    meta["medium"].update(
        {
            "return": medium,
            "normalised": normalised_score(medium, rand, expert),
            "episodes": episodes,
        }
    )
    js = b.path.with_suffix(".json")
    tmp = js.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")
    tmp.replace(js)
    forget_bundle(b.path)
    log(
        f"{task_id}: random {rand:.2f}  medium {medium:.2f} ({meta['medium']['normalised']:.1f})"
        f"  expert {expert:.2f}  ({episodes} episodes each) -> {js}"
    )
    return meta

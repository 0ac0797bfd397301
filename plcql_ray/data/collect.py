"""Roll out a behaviour policy in a task's real environment and write a dataset."""

from __future__ import annotations

import os

import numpy as np
from tqdm.auto import tqdm

from plcql_ray.behaviour.rollout import random_returns, task_env
from plcql_ray.behaviour.store import load_bundle, reference_returns
from plcql_ray.core.config import ConfigError
from plcql_ray.data.schema import DatasetCard
from plcql_ray.data.writer import DatasetWriter
from plcql_ray.envs import Task, get_task
from plcql_ray.envs.rollout import MeanActor, Policy, random_policy, run_episode

# OMAR's four qualities: uniform-random actions; the final (expert) policy and the
# half-normalised-return (medium) snapshot, both with the learner's exploration noise;
# and medium-replay, what the learner collected until it reached medium.
QUALITIES = ("random", "medium-replay", "medium", "expert")
# CFCQL's SMAC recipe adds *mixed*: medium and expert data in equal parts (CFCQL draws
# 2,500 episodes of each from its medium and expert files; here half the transitions are
# collected with each policy). Which qualities a task builds by default: ``Task.qualities``.
ALL_QUALITIES = (*QUALITIES, "mixed")


BEHAVIOUR_STREAM = 1  # spawn key of the behaviour policy's RNG stream in `collect`


def empty_card(task: Task, quality: str, behaviour_policy: str, seed: int | None) -> DatasetCard:
    spec = task.spec
    return DatasetCard(
        task=spec.task_id,
        agent_ids=list(spec.agent_ids),
        obs_sizes=list(spec.obs_sizes),
        action_kind=spec.action_kind,
        action_sizes=list(spec.action_sizes),
        action_low=[list(x) for x in spec.action_low] if spec.action_low else None,
        action_high=[list(x) for x in spec.action_high] if spec.action_high else None,
        num_actions=list(spec.num_actions) if spec.num_actions else None,
        state_size=spec.state_size,
        episode_length=spec.episode_length,
        quality=quality,
        behaviour_policy=behaviour_policy,
        seed=seed,
        reference_returns=reference_returns(task),
        reward=spec.reward,
        state=spec.state,
        has_agent_rewards=True,
        env_settings=dict(spec.env_settings),
        generator={"packages": task.package_versions()},
    )


def _bundle_facts(task_id: str) -> dict:
    import hashlib

    b = load_bundle(task_id)
    digest = hashlib.sha256(b.path.with_suffix(".npz").read_bytes()).hexdigest()
    return {
        "bundle": b.path.name,
        "npz_sha256": digest,
        "trainer": b.meta.get("trainer"),
        "noise": b.meta.get("noise"),
        "reference_returns": b.meta.get("reference_returns"),
    }


def behaviour_plan(
    task: Task, quality: str, transitions: int | None
) -> tuple[list[tuple[Policy, int]], str, dict]:
    """[(policy, transitions)] segments, a description and provenance for ``quality``.

    ``transitions=None`` means the quality's natural size: only medium-replay has one
    (every step the learner took until medium); the others need a count.
    """
    scripted = task.scripted_behaviour(quality)
    if scripted is not None:
        if transitions is None:
            raise ConfigError(f"quality {quality!r} needs a number of transitions")
        return [(scripted[0], transitions)], scripted[1], {}
    if quality not in ALL_QUALITIES:
        raise ConfigError(
            f"unknown quality {quality!r}; available: {', '.join(ALL_QUALITIES + task.qualities)}"
        )
    if transitions is not None and transitions <= 0:
        raise ConfigError(f"transitions must be positive, got {transitions}")
    if quality == "random":
        if transitions is None:
            raise ConfigError("quality 'random' needs a number of transitions")
        return (
            [(random_policy(task), transitions)],
            "uniform random over each agent's action space",
            {},
        )
    b = load_bundle(task.spec.task_id)
    facts = _bundle_facts(task.spec.task_id)
    if quality in ("expert", "medium"):
        if transitions is None:
            raise ConfigError(f"quality {quality!r} needs a number of transitions")
        m = b.meta[quality]
        if b.meta.get("scripted"):
            desc = (
                f"{quality}: the scripted controller at gain {m['gain']:.3f} (return "
                f"{m['return']:.2f}) with exploration noise {b.meta['noise']}"
            )
        else:
            desc = (
                f"{quality} snapshot (env step {m['step']} of online training, return "
                f"{m['return']:.2f}) with exploration noise {b.meta['noise']}"
            )
        return [(b.policy(quality, task).act, transitions)], desc, {**facts, "snapshot": m}
    if quality == "mixed":
        if transitions is None:
            raise ConfigError("quality 'mixed' needs a number of transitions")
        half = transitions // 2
        desc = (
            f"mixed: medium and expert in equal parts ({half} and {transitions - half} "
            f"transitions), each with exploration noise {b.meta['noise']}"
        )
        return (
            [
                (b.policy("medium", task).act, half),
                (b.policy("expert", task).act, transitions - half),
            ],
            desc,
            {**facts, "snapshots": {k: b.meta[k] for k in ("medium", "expert")}},
        )
    schedule = b.meta["medium_replay"]["schedule"]
    total = sum(x["steps"] for x in schedule)
    want = total if transitions is None else min(transitions, total)
    segments, done = [], 0
    cum = 0
    for x in schedule:
        cum += x["steps"]
        target = round(want * cum / total) - done  # cumulative rounding: sums to ``want``
        done += target
        if target <= 0:
            continue
        pol = random_policy(task) if x["policy"] == "random" else b.policy(x["policy"], task).act
        segments.append((pol, target))
    if b.meta.get("scripted"):
        desc = (
            f"medium-replay: uniform warm-up, then the scripted controller at gains "
            f"rising to medium's ({total} env steps, {len(schedule)} segments), "
            f"{want} transitions"
        )
    else:
        desc = (
            f"medium-replay: the online learner's behaviour until medium ({total} env "
            f"steps, {len(schedule)} segments: warm-up then snapshots), {want} "
            "transitions"
        )
    return segments, desc, {**facts, "schedule": schedule, "scale": want / total}


def collect(
    task_id: str,
    quality: str,
    transitions: int | None,
    out: str | os.PathLike,
    seed: int = 0,
    shard_rows: int = 100_000,
    overwrite: bool = False,
    progress: bool = True,
) -> DatasetCard:
    """Collect ``quality`` data (whole episodes, at least the asked-for transitions of
    each behaviour segment) from the task's real env into a new dataset at ``out``.

    Deterministic given ``seed``: the same seed gives byte-identical shards.
    """
    task = get_task(task_id)
    segments, desc, facts = behaviour_plan(task, quality, transitions)
    card = empty_card(task, quality, desc, seed)
    if facts:
        refs = facts.pop("reference_returns", None)
        card.generator["behaviour"] = facts
        if refs:  # the references measured with the very bundle that generates the data
            card.reference_returns = {"random": refs["random"], "expert": refs["expert"]}
    # the behaviour's own stream, apart from the env's: one generator seeded with `seed`
    # for both drew the first episode's first random actions equal to the agents' and
    # landmarks' start positions (the env's reset draws them from default_rng(seed) too)
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(BEHAVIOUR_STREAM,)))
    tenv = task_env(task)
    total = sum(n for _, n in segments)
    with (
        DatasetWriter(out, card, shard_rows=shard_rows, overwrite=overwrite) as writer,
        tqdm(
            total=total, unit="step", desc=f"collect {task_id}/{quality}", disable=not progress
        ) as bar,
    ):
        first, done, goal = True, 0, 0
        for policy, n in segments:
            goal += n
            while done < goal:
                ep = run_episode(tenv, policy, rng, seed=seed if first else None)
                first = False
                writer.add_episode(won=getattr(tenv.env, "won", None), **ep)
                done += len(ep["reward"])
                bar.update(len(ep["reward"]))
    tenv.close()
    return writer.card


def evaluate_random_returns(
    task_id: str, episodes: int = 1000, seed: int = 0, opponent: MeanActor | None = None
) -> np.ndarray:
    """Episode returns of the uniform-random policy (the 'random' reference)."""
    return random_returns(get_task(task_id), episodes, seed, opponent)

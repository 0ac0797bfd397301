"""Round trips through both readers, padding, atomic writes."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pyarrow.parquet as pq
import pytest

from plcql_ray.data import DatasetError, load_arrays, validate_dataset
from plcql_ray.data.reader import iter_batches, read_dataset
from plcql_ray.data.schema import CARD_METADATA_KEY, columns_for
from plcql_ray.data.writer import DatasetWriter
from tests.conftest import synthetic_card, synthetic_episode, write_synthetic


def _expected_rows(card, eps):
    """What the dataset should contain, built independently of the writer."""
    out = {c.name: [] for c in columns_for(card)}
    for e, ep in enumerate(eps):
        T = len(ep["reward"])
        nxt = np.zeros_like(ep["actions"])
        nxt[:-1] = ep["actions"][1:]
        full = dict(
            ep,
            episode_id=np.full(T, e),
            t=np.arange(T),
            next_actions=nxt,
            has_next_actions=np.arange(T) < T - 1,
        )
        for c in columns_for(card):
            out[c.name].append(np.asarray(full[c.name]))
    return {k: np.concatenate(v) for k, v in out.items()}


@pytest.mark.parametrize("discrete", [False, True])
def test_round_trip_numpy_reader_exact(tmp_path, discrete):
    card = synthetic_card(discrete=discrete)
    card, eps = write_synthetic(tmp_path / "d", card=card, episodes=7, shard_rows=10)
    assert len(card.shards) > 1  # several shards exercised
    got = load_arrays(tmp_path / "d")
    want = _expected_rows(card, eps)
    for c in columns_for(card):
        assert got[c.name].dtype == c.dtype, c.name
        assert got[c.name].shape == (35, *c.shape), c.name
        np.testing.assert_array_equal(got[c.name], want[c.name].astype(c.dtype), err_msg=c.name)


def test_heterogeneous_padding_round_trips(tmp_path):
    card = synthetic_card(obs_sizes=(3, 7, 5), action_sizes=(1, 4, 2))
    card, eps = write_synthetic(tmp_path / "d", card=card, episodes=3)
    assert card.obs_sizes == [3, 7, 5] and card.action_sizes == [1, 4, 2]
    got = load_arrays(tmp_path / "d")
    assert got["obs"].shape[1:] == (3, 7) and got["actions"].shape[1:] == (3, 4)
    assert np.all(got["obs"][:, 0, 3:] == 0) and np.all(got["actions"][:, 0, 1:] == 0)
    np.testing.assert_array_equal(got["obs"][:5, 1, :], eps[0]["obs"][:, 1, :])


def test_card_in_schema_metadata_and_tensor_types(synthetic_dataset):
    path, card, _ = synthetic_dataset
    schema = pq.read_schema(path / card.shards[0]["file"])
    meta = json.loads(schema.metadata[CARD_METADATA_KEY])
    assert meta["task"] == "test/synthetic" and "shards" not in meta
    assert schema.field("obs").type.extension_name == "arrow.fixed_shape_tensor"
    # pyarrow alone recovers the full shape; pandas sees the flat storage per row
    table = pq.read_table(path / card.shards[0]["file"])
    assert table.column("obs").combine_chunks().to_numpy_ndarray().shape[1:] == (2, 6)
    assert table.to_pandas()["obs"].iloc[0].shape == (12,)


def test_iter_batches_covers_every_row_once(synthetic_dataset):
    path, card, _ = synthetic_dataset
    seen = np.concatenate([b["episode_id"] * 100 + b["t"] for b in iter_batches(path, 7, seed=3)])
    assert len(seen) == card.transitions and len(np.unique(seen)) == card.transitions
    b = next(iter_batches(path, 4, as_torch=True))
    assert tuple(b["obs"].shape) == (4, 2, 6)


def test_exception_inside_writer_leaves_nothing(tmp_path):
    card = synthetic_card()
    rng = np.random.default_rng(0)
    from plcql_ray.data.writer import DatasetWriter

    with pytest.raises(RuntimeError), DatasetWriter(tmp_path / "d", card, shard_rows=5) as w:
        w.add_episode(**synthetic_episode(card, 5, rng))
        w.add_episode(**synthetic_episode(card, 5, rng))
        raise RuntimeError("interrupted")
    assert not (tmp_path / "d").exists()
    assert list(tmp_path.iterdir()) == []


def test_killed_writer_leaves_no_complete_looking_dataset(tmp_path):
    """A process killed mid-write (after shards were flushed) leaves no dataset at `out`."""
    code = f"""
import os, numpy as np
from tests.conftest import synthetic_card, synthetic_episode
from plcql_ray.data.writer import DatasetWriter
card = synthetic_card(); rng = np.random.default_rng(0)
w = DatasetWriter({str(tmp_path / "d")!r}, card, shard_rows=5)
for _ in range(4):
    w.add_episode(**synthetic_episode(card, 5, rng))
os._exit(9)
"""
    r = subprocess.run(
        [sys.executable, "-c", code], cwd=str(__import__("pathlib").Path(__file__).parents[2])
    )
    assert r.returncode == 9
    assert not (tmp_path / "d").exists()
    with pytest.raises(DatasetError, match="no such dataset"):
        validate_dataset(tmp_path / "d")
    leftovers = [p for p in tmp_path.iterdir()]
    assert all(".tmp-" in p.name and not (p / "card.json").exists() for p in leftovers)


def test_writer_refuses_to_clobber(synthetic_dataset):
    path, card, _ = synthetic_dataset
    from plcql_ray.data.writer import DatasetWriter

    with pytest.raises(DatasetError, match="exists and is not empty"):
        DatasetWriter(path, card)


def test_same_seed_same_checksums(tmp_path):
    a, _ = write_synthetic(tmp_path / "a", seed=5)
    b, _ = write_synthetic(tmp_path / "b", seed=5)
    assert [s["sha256"] for s in a.shards] == [s["sha256"] for s in b.shards]


@pytest.mark.ray
@pytest.mark.parametrize("discrete", [False, True])
def test_ray_data_reader_matches_numpy_reader(tmp_path, ray_2cpu, discrete):
    # several shards; one pass over the dataset (each pass is a Ray Data job)
    card, _ = write_synthetic(
        tmp_path / "d", card=synthetic_card(discrete=discrete), episodes=8, shard_rows=10
    )
    assert len(card.shards) >= 2
    ds = read_dataset(tmp_path / "d")
    want = load_arrays(tmp_path / "d")
    batches = list(ds.iter_batches(batch_size=None, batch_format="numpy"))
    batch = {k: np.concatenate([b[k] for b in batches]) for k in batches[0]}
    assert len(batch["t"]) == card.transitions
    order = np.lexsort((batch["t"], batch["episode_id"]))
    for c in columns_for(card):
        got = np.asarray(batch[c.name])[order]
        assert got.shape == want[c.name].shape, c.name
        assert got.dtype == c.dtype, c.name
        np.testing.assert_array_equal(got, want[c.name], err_msg=c.name)


def test_content_digest_ignores_the_encoding_and_sees_values(tmp_path):
    """The decoded-value digest is the same for two encodings of the same numbers (the
    file checksums differ), and differs when one value does."""
    from plcql_ray.data.schema import columns_for, content_sha256, to_numpy

    card = synthetic_card(episode_length=5)
    rng = np.random.default_rng(3)
    eps = [synthetic_episode(card, 5, rng, truncated=False) for _ in range(4)]
    cards = []
    for name, comp in (("z", "zstd"), ("s", "snappy")):
        with DatasetWriter(
            tmp_path / name, synthetic_card(episode_length=5), shard_rows=8, compression=comp
        ) as w:
            for ep in eps:
                w.add_episode(**ep)
        cards.append(w.card)
    z, s = cards
    assert [x["sha256"] for x in z.shards] != [x["sha256"] for x in s.shards]
    assert [x["content_sha256"] for x in z.shards] == [x["content_sha256"] for x in s.shards]
    # the digest of the shard's arrays as the reader decodes them
    cols = columns_for(z)
    table = pq.read_table(tmp_path / "z" / z.shards[0]["file"])
    arrays = {c.name: to_numpy(table.column(c.name), c) for c in cols}
    assert content_sha256(arrays, cols) == z.shards[0]["content_sha256"]
    arrays["reward"] = arrays["reward"].copy()
    arrays["reward"][0] = np.nextafter(arrays["reward"][0], np.float32(np.inf))
    assert content_sha256(arrays, cols) != z.shards[0]["content_sha256"]


@pytest.mark.parametrize(
    "shards,user,want", [(1, None, "1"), (25, None, "3"), (1000, None, "32"), (25, "7", "7")]
)
def test_read_sizes_the_footer_reader_pool_to_the_shards(monkeypatch, shards, user, want):
    """Ray's Parquet reader starts RAY_DATA_PARQUET_FOOTER_NUM_ACTORS processes per read
    (32 by default): read_dataset asks for one per 10 shards, for its own read only, and
    keeps a value the user set."""
    import os
    import types

    import ray.data

    from plcql_ray.data import reader

    key = "RAY_DATA_PARQUET_FOOTER_NUM_ACTORS"
    if user is None:
        monkeypatch.delenv(key, raising=False)
    else:
        monkeypatch.setenv(key, user)
    card = types.SimpleNamespace(shards=[{"file": f"part-{i:05d}.parquet"} for i in range(shards)])
    monkeypatch.setattr(reader, "load_card", lambda path: card)
    seen = {}

    def fake_read(paths, **kw):
        seen.update(paths=paths, actors=os.environ.get(key))
        return "dataset"

    monkeypatch.setattr(ray.data, "read_parquet", fake_read)
    assert reader.read_dataset("/data/d") == "dataset"
    assert seen["actors"] == want and len(seen["paths"]) == shards
    assert os.environ.get(key) == user  # restored after the call

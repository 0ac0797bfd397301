"""Verification of a dataset's bytes against its card, and the row checks, without Ray."""

from __future__ import annotations

import numpy as np
import pytest

from plcql_ray.data.schema import DatasetError
from plcql_ray.data.values import Bounds, check_rows
from plcql_ray.data.verify import read_failure, verify_dataset
from tests import damage
from tests.conftest import synthetic_card, write_synthetic


@pytest.fixture
def ds(tmp_path):
    card, _ = write_synthetic(tmp_path / "ds", shard_rows=5)
    assert len(card.shards) >= 3
    return tmp_path / "ds"


def test_a_sound_dataset_passes_every_mode_and_says_what_it_checked(ds):
    full = verify_dataset(ds, "full")
    assert full.mode == "full" and full.shards >= 3
    assert full.bytes == sum(p.stat().st_size for p in ds.glob("*.parquet"))
    assert verify_dataset(ds, "size").bytes == 0  # nothing hashed
    assert verify_dataset(ds, "none").to_dict()["mode"] == "none"
    assert verify_dataset(ds, "full", rows=True).shards == full.shards


@pytest.mark.parametrize(
    "hurt,modes,pattern",
    [
        (damage.rewards_1000, ("full", "size"), r"part-00001\.parquet: size: expected \d+ bytes"),
        (
            damage.same_size_edit,
            ("full",),
            r"part-00001\.parquet: sha256: expected [0-9a-f]{12}"
            r"\.\.\., found [0-9a-f]{12}\.\.\. \(contents changed\)",
        ),
        (
            damage.truncated,
            ("full", "size"),
            r"part-00001\.parquet: size: expected \d+ bytes, "
            r"found \d+ \(truncated",
        ),
        (damage.missing, ("full", "size"), r"part-00001\.parquet: missing: listed in card\.json"),
        (damage.extra, ("full", "size"), r"part-00099\.parquet: extra shard: on disk"),
        (
            damage.renamed_column,
            ("full", "size"),
            r"part-00001\.parquet: columns: missing \['reward'\]; not in the format \['rewards'\]",
        ),
    ],
)
def test_each_failing_shard_is_named_with_what_was_expected_and_found(ds, hurt, modes, pattern):
    hurt(ds)
    for mode in modes:
        with pytest.raises(DatasetError, match=pattern) as e:
            verify_dataset(ds, mode)
        assert f"dataset failed verification ({mode}; 1 problem" in str(e.value)
    verify_dataset(ds, "none")  # the card alone still parses


def test_several_bad_shards_give_one_line_each(ds):
    damage.truncated(ds)
    damage.extra(ds)
    (ds / "part-00002.parquet").unlink()
    with pytest.raises(DatasetError) as e:
        verify_dataset(ds, "full")
    lines = str(e.value).splitlines()
    assert "3 problems" in lines[0] and len(lines) == 4
    assert [ln.split(": ")[0].rsplit("/", 1)[-1] for ln in lines[1:]] == [
        "part-00099.parquet",
        "part-00001.parquet",
        "part-00002.parquet",
    ]


def test_size_mode_reads_the_footer_where_the_card_records_no_size(ds):
    import json

    card = json.loads((ds / "card.json").read_text())
    for s in card["shards"]:
        s.pop("bytes")  # a card written before sizes were recorded
    (ds / "card.json").write_text(json.dumps(card))
    damage.truncated(ds)
    with pytest.raises(DatasetError, match=r"part-00001\.parquet: unreadable: .*magic bytes"):
        verify_dataset(ds, "size")
    with pytest.raises(DatasetError, match=r"part-00001\.parquet: sha256"):
        verify_dataset(ds, "full")


def test_a_card_from_a_newer_format_is_refused_by_its_version(ds):
    damage.newer_format(ds)
    with pytest.raises(
        DatasetError,
        match=r"field 'format_version': expected 1, found 2; "
        "written by a newer plcql_ray",
    ):
        verify_dataset(ds, "none")


def test_rows_mode_finds_bad_values_a_rechecksummed_card_hides(ds):
    damage.nan_reward(ds, row=3)
    verify_dataset(ds, "full")  # the bytes are what the card says
    with pytest.raises(
        DatasetError,
        match=r"part-00001\.parquet: column 'reward': NaN or inf "
        "at row 3",
    ):
        verify_dataset(ds, "full", rows=True)


def test_check_rows_against_numpy_built_cases():
    card = synthetic_card()
    b = Bounds.from_card(card)  # agent 0: 2 dims, agent 1: 3 dims, all in [-1, 1]
    a = np.zeros((4, 2, 3), np.float32)
    ok = {"reward": np.zeros(4, np.float32), "actions": a}
    assert check_rows(ok, b) is None
    a2 = a.copy()
    a2[2, 0, 2] = 0.5  # agent 0's padding dimension must stay 0 (its bound is [0, 0])
    assert check_rows({"actions": a2}, b) == ("actions", 2, "action outside the card's bounds")
    a3 = a.copy()
    a3[1, 1, 2] = 1.0 + 2e-5
    assert check_rows({"actions": a3}, b)[:2] == ("actions", 1)
    a3[1, 1, 2] = 1.0 + 5e-6  # float32 rounding of the bound is tolerated
    assert check_rows({"actions": a3}, b) is None
    r = np.zeros(4, np.float32)
    r[3] = np.inf
    assert check_rows({"reward": r}, b) == ("reward", 3, "NaN or inf")

    d = Bounds.from_card(synthetic_card(discrete=True))  # 3 and 5 actions
    legal = np.ones((3, 2, 5), np.uint8)
    legal[:, 0, 3:] = 0
    acts = np.array([[0, 4], [2, 1], [1, 0]])
    assert check_rows({"actions": acts, "legal_actions": legal}, d) is None
    assert check_rows({"actions": np.array([[0, 5]] * 3), "legal_actions": legal}, d)[:2] == (
        "actions",
        0,
    )
    legal2 = legal.copy()
    legal2[1, 1, 1] = 0  # row 1 takes action 1 for agent 1, which is now illegal
    assert check_rows({"actions": acts, "legal_actions": legal2}, d) == (
        "actions",
        1,
        "illegal action (not in legal_actions)",
    )


def test_read_failure_recovers_the_message_a_ray_data_error_carries(ds):
    from plcql_ray.data.reader import load_card

    card = load_card(ds)

    class UserCodeException(Exception):  # Ray Data's wrapper, which loses the cause
        pass

    text = (
        "ray::ReadFiles->MapBatches(prelearn_batch)()\n  File prelearn.py\n"
        "plcql_ray.data.schema.DatasetError: /x/part-00001.parquet: column 'reward': NaN "
        "or inf at row 3 (episode 1, t 3); the dataset is bad\n\nThe above ..."
    )
    got = read_failure(RuntimeError(text), ds, card)
    assert str(got).startswith("/x/part-00001.parquet: column 'reward': NaN or inf at row 3")
    assert read_failure(ValueError("a bug of ours"), ds, card) is None
    # the message lost too: the rows are scanned for it
    damage.nan_reward(ds, row=4)
    got = read_failure(UserCodeException("UDF failed to process a data block."), ds, card)
    assert "part-00001.parquet: column 'reward': NaN or inf at row 4" in str(got)
    # a truncated shard behind a pyarrow error is named by its footer
    damage.truncated_checksummed(ds)
    import pyarrow as pa

    got = read_failure(pa.ArrowInvalid("magic bytes"), ds, card)
    assert "part-00001.parquet: unreadable Parquet file in dataset" in str(got)


def test_the_pre_learner_names_a_bad_rows_shard_and_its_row(ds):
    """What a Ray Data map over the shards hands the pre-learner: a batch with the
    reader's ``path`` column; the row is found again in the shard by episode and step."""
    import pyarrow.parquet as pq

    from plcql_ray.data.prelearn import prelearn_batch
    from plcql_ray.data.reader import load_card
    from plcql_ray.data.schema import columns_for, to_numpy

    damage.action_out_of_bounds(ds, row=2)
    card = load_card(ds)
    table = pq.read_table(ds / damage.SHARD)
    batch = {c.name: to_numpy(table.column(c.name), c) for c in columns_for(card)}
    batch["path"] = np.array([str(ds / damage.SHARD)] * table.num_rows, object)
    sound = {k: v[3:] for k, v in batch.items()}  # the rows after the bad one
    assert prelearn_batch(sound, False, bounds=Bounds.from_card(card), dataset=str(ds))
    late = {k: v[1:] for k, v in batch.items()}  # the bad row is the batch's row 1
    with pytest.raises(
        DatasetError,
        match=rf"{ds}/part-00001\.parquet: column 'actions': "
        r"action outside the card's bounds at row 2 "
        r"\(episode \d+, t \d+\)",
    ):
        prelearn_batch(late, False, bounds=Bounds.from_card(card), dataset=str(ds))
    prelearn_batch(late, False)  # without bounds: no check (the training's choice)

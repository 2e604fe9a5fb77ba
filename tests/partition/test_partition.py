import pandas as pd

from clap.partition.oracle import partition_from_oracle, validation_split


def test_partition_from_oracle_keeps_scenario_roadblocks(tmp_path):
    oracle = pd.DataFrame({
        "token": ["a", "b", "c", "d"], "split": ["trainval", "trainval", "test", "trainval"],
        "roadblock_id": ["rb1", "rb1", "rb1", "rb0"], "scenario": ["stop_sign", "stop_sign", "stop_sign", "ordinary"],
        "phase": ["during", "before", "during", "none"], "is_challenging": [True, False, True, False],
        "fine_label": ["stop_static__lane_keep__yield_stop_high__low", None, "x__y__z__w", None],
        "nominal_ade": [1.0, 0.1, 2.0, 0.0],
    })
    path = tmp_path / "labels.parquet"
    oracle.to_parquet(path)
    table = partition_from_oracle(path)
    assert table["token"].to_pylist() == ["a", "b", "c"]
    assert table["source"].to_pylist() == ["oracle"] * 3
    assert table["fine_label"].to_pylist()[1] is None
    assert partition_from_oracle(path, scenario_only=False).num_rows == 4


def test_validation_holds_out_one_whole_traversal_per_roadblock():
    partition = pd.DataFrame({"token": list("abcdef"), "roadblock_id": ["r1"] * 4 + ["r2"] * 2,
                              "split": ["trainval"] * 5 + ["test"]})
    samples = pd.DataFrame({"token": list("abcdef"), "log_name": ["L1", "L1", "L2", "L2", "L3", "L9"]})
    split = validation_split(partition, samples).to_pandas().set_index("token")
    assert split.role.to_dict() == {"a": "train", "b": "train", "c": "val", "d": "val", "e": "train"}

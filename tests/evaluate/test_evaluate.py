"""Evaluation pieces on hand-made numbers: subsets, phases, frame-weighted means over seeds, job plans, notice."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import torch

from clap.errors import ClapError
from clap.evaluate.notice import hint_words, notice_hints, words_for_roadblocks
from clap.evaluate.subsets import subset_rows
from clap.evaluate.summary import coverage_warnings, gate_rates, method_means
from clap.jobs.run import longest_first, plan_jobs
from clap.methods.registry import ALL_METHODS
from clap.partition.frames import MERGED, _phases, roadblocks_of, training_frame_counts
from clap.planner.data import SCENE_WORDS
from tests.fakes.planners import fake_data, random_planner


def test_subset_rows_split_normal_frames_by_phase():
    rbs = ["a", "a", "a", "a", "b", None]
    ade = np.array([1.0, 2.0, 3.0, 5.0, 7.0, 9.0])
    hard = np.array([True, False, False, True, False, False])
    phase = np.array(["challenging", "before", "after", "challenging", "no_event", "before"])
    rows = {(r.roadblock_id, r.subset): (r.ade, r.n_frames) for r in subset_rows(rbs, ade, ade * 2, hard, phase)}
    assert rows == {("a", "hard"): (3.0, 2), ("a", "normal"): (2.5, 2), ("a", "normal_before"): (2.0, 1),
                    ("a", "normal_after"): (3.0, 1), ("b", "normal"): (7.0, 1), ("b", "normal_no_event"): (7.0, 1)}


def test_phases_come_from_the_challenging_frames_of_the_same_drive():
    frames = pd.DataFrame({"log_name": ["L"] * 5 + ["M"], "roadblock_id": ["r"] * 6,
                           "timestamp_us": [1, 2, 3, 4, 5, 1], "is_challenging": [False, True, False, True, False, False]})
    assert list(_phases(frames)) == ["before", "challenging", "during", "challenging", "after", "no_event"]


def test_method_means_weight_frames_within_a_seed_then_average_seeds():
    rows = []
    for seed, (a, b) in enumerate([(1.0, 4.0), (3.0, 4.0)]):
        rows += [{"method": "clap_paper", "seed": seed, "roadblock_id": "r1", "subset": "hard", "ade": a, "n_frames": 1},
                 {"method": "clap_paper", "seed": seed, "roadblock_id": "r2", "subset": "hard", "ade": b, "n_frames": 3},
                 {"method": "clap_paper", "seed": seed, "roadblock_id": "r1", "subset": "normal", "ade": 1.0,
                  "n_frames": 4}]
    means = method_means(pd.DataFrame(rows))["clap_paper"]
    # seed 0: hard (1 + 12) / 4 = 3.25; seed 1: (3 + 12) / 4 = 3.75
    assert means["hard"] == pytest.approx(3.5)
    assert means["normal"] == pytest.approx(1.0)
    assert means["overall"] == pytest.approx(((13 + 4) / 8 + (15 + 4) / 8) / 2)
    assert means["n_seeds"] == 2 and means["hard_std"] == pytest.approx(np.std([3.25, 3.75], ddof=1))


def test_gate_rates_count_the_frames_the_rule_gave_the_prompts_against_the_labels():
    def row(method, seed, rb, subset, n):
        return {"method": method, "seed": seed, "roadblock_id": rb, "subset": subset, "ade": 1.0, "n_frames": n}

    rows = [row("soft_prompt", 0, "r1", "hard", 10), row("soft_prompt", 0, "r1", "normal", 5)]
    for seed, (hard_on, normal_on) in enumerate([(8, 1), (6, 0)]):
        rows += [row("clap", seed, "r1", "hard", 6), row("clap", seed, "r2", "hard", 4),
                 row("clap", seed, "r1", "normal", 5), row("clap", seed, "r1", "hard_gated_on", hard_on - 2),
                 row("clap", seed, "r2", "hard_gated_on", 2)]
        if normal_on:
            rows.append(row("clap", seed, "r1", "normal_gated_on", normal_on))
    rates = gate_rates(pd.DataFrame(rows))
    assert set(rates) == {"clap"}  # no rule, no rates
    assert rates["clap"]["hard_on"] == pytest.approx((0.8 + 0.6) / 2)
    assert rates["clap"]["normal_on"] == pytest.approx((0.2 + 0.0) / 2)
    assert rates["clap"]["balanced_accuracy"] == pytest.approx((0.7 + 0.9) / 2)


def test_plan_jobs_one_per_roadblock_method_and_seed():
    jobs = plan_jobs(["r1", "r2"], list(ALL_METHODS), [0, 1, 2], "test")
    by = pd.DataFrame([{"method": j.method, "scope": j.scope, "seed": j.seed} for j in jobs])
    counts = by.groupby("method").size().to_dict()
    per_roadblock = ("soft_prompt", "soft_prompt_gated", "soft_prompt_mixture", "clap_paper", "clap_paper_no_stage1",
                     "clap_paper_random_dir", "clap", "clap_no_stage1", "clap_random_dir", "clap_gated", "clap_aug",
                     "soft_prompt_aug", "lora", "lora_gated")
    assert counts == {"frozen": 2, "notice": 2, "merged": 3, "clap_merged": 3, **{m: 6 for m in per_roadblock}}
    assert set(by[by.method.isin(["merged", "clap_merged"])].scope) == {MERGED}
    assert len(set(jobs)) == len(jobs)
    assert {j.eval_views for j in jobs} == {("clear",)}
    # shifted views go to the methods Table 3 compares (frozen and the augmentation pairs), clear ones to every job
    shifted = plan_jobs(["r1"], list(ALL_METHODS), [0], "test", eval_views=("clear", "rain/edited", "dusk/world"))
    views = {j.method: j.eval_views for j in shifted}
    assert {m for m, v in views.items() if v != ("clear",)} == {"frozen", "clap", "clap_aug", "soft_prompt",
                                                               "soft_prompt_aug"}
    assert views["clap_aug"] == ("clear", "rain/edited", "dusk/world")
    with pytest.raises(ClapError, match="image view 'fog'"):
        plan_jobs(["r1"], ["frozen"], [0], "test", eval_views=("fog",))
    with pytest.raises(ClapError, match="unknown method 'clap_magic'"):
        plan_jobs(["r1"], ["clap_magic"], [0], "test")


def test_longest_jobs_are_submitted_first_and_nothing_is_lost():
    jobs = plan_jobs(["small", "big"], ["frozen", "clap", "soft_prompt", "clap_merged", "clap_paper"], [0, 1], "test")
    ordered = longest_first(jobs, {"small": 40, "big": 90})
    assert sorted(ordered, key=jobs.index) == jobs  # a reordering, nothing added or dropped
    kinds = [(j.method, j.scope) for j in ordered]
    # clap trains P_A on in stage 2 (1.5 per frame): merged 1.5 x 130 (every roadblock's frames), soft prompt
    # 2 x 90, clap 1.5 x 90, clap_paper 90, soft prompt 2 x 40, clap 1.5 x 40, clap_paper 40
    order = [("clap_merged", MERGED), ("soft_prompt", "big"), ("clap", "big"), ("clap_paper", "big"),
             ("soft_prompt", "small"), ("clap", "small"), ("clap_paper", "small")]
    assert kinds[:14] == [kind for kind in order for _ in range(2)]
    assert set(kinds[14:]) == {("frozen", "small"), ("frozen", "big")}
    assert [j.seed for j in ordered[:2]] == [0, 1]  # ties keep their order


def test_training_frame_counts_follow_the_protocol():
    part = pd.DataFrame({"token": list("abcdef"), "split": ["trainval"] * 5 + ["test"],
                         "roadblock_id": ["r1", "r1", "r1", "r2", "r2", "r1"],
                         "is_challenging": [True, False, False, True, False, True]})
    assert training_frame_counts(part) == {"r1": 3, "r2": 2}
    roles = pd.DataFrame({"token": list("abcde"), "role": ["train", "train", "val", "train", "train"]})
    assert training_frame_counts(part, roles) == {"r1": 2, "r2": 2}


def test_roadblocks_need_both_challenging_and_normal_trainval_frames():
    part = pd.DataFrame({"roadblock_id": ["a", "a", "b", "c", "c"], "split": ["trainval"] * 4 + ["test"],
                         "is_challenging": [True, False, True, False, True]})
    assert roadblocks_of(part) == ["a"]


def test_notice_hints_reach_the_planner_as_hint_tokens():
    hints = notice_hints()
    words = words_for_roadblocks({"rb1": "stop_sign"}, hints)
    assert "stop_sign" in words["rb1"]
    model = random_planner(0)
    batch = fake_data().batch(np.arange(2))
    noticed = model.notice(batch, words["rb1"])
    assert noticed["hints"][:, 0].tolist() == [SCENE_WORDS.index("stop_sign")] * 2
    # words outside the planner's hint vocabulary have no token; they do not fail
    assert torch.equal(model.notice(batch, hint_words("a quiet road"))["hints"], torch.zeros_like(batch["hints"]))
    with pytest.raises(ClapError, match="no hint"):
        words_for_roadblocks({"rb9": "volcano"}, hints)


def test_every_scenario_kind_has_a_notice_hint_with_a_planner_word():
    from clap.sim.scenarios import SCENARIO_TYPES

    hints = notice_hints()
    for kind in SCENARIO_TYPES:
        assert any(w in SCENE_WORDS for w in hint_words(hints[kind])), kind


def test_roadblocks_of_the_validation_protocol_need_both_classes_in_train_and_a_held_out_traversal():
    part = pd.DataFrame({"token": list("abcdefg"), "roadblock_id": ["a"] * 4 + ["b"] * 3, "split": ["trainval"] * 7,
                         "is_challenging": [True, False, True, False, True, False, False]})
    roles = pd.DataFrame({"token": list("abcdefg"), "role": ["train", "train", "val", "val", "train", "val", "train"]})
    # a: both classes in train and a val traversal; b: train holds e (hard) and g (normal), val holds f
    assert roadblocks_of(part, roles) == ["a", "b"]
    roles.loc[roles.token == "g", "role"] = "val"  # b's train role now has challenging frames only
    assert roadblocks_of(part, roles) == ["a"]
    roles.loc[roles.token.isin(["c", "d"]), "role"] = "train"  # a has no held-out traversal left
    assert roadblocks_of(part, roles) == []


def test_the_demo_the_refresh_and_prompts_train_share_one_default_list_and_default_names_the_ablations():
    from clap.methods.registry import DEFAULT_METHODS, DEMO_METHODS, METHOD_LISTS
    from clap.refresh.config import Prompts
    from clap.refresh.template import TemplateOptions
    from clap_cli.options import DemoMethodsOpt
    from clap_cli.resolve import prompts_record

    assert Prompts().methods == TemplateOptions().methods == prompts_record(None).methods == DEMO_METHODS
    assert METHOD_LISTS[DemoMethodsOpt.default] == DEMO_METHODS
    assert {"clap", "clap_no_stage1", "clap_random_dir", "soft_prompt", "soft_prompt_mixture", "frozen"} <= set(
        DEFAULT_METHODS) and set(DEFAULT_METHODS) <= set(ALL_METHODS)


def test_a_method_changes_how_it_trains_but_never_the_shared_budget():
    from clap.jobs.run import PromptJob
    from clap.methods.registry import METHODS, Method, ablation_groups, scope_pairs
    from clap.methods.settings import ClapSettings, SettingsError

    base = ClapSettings(m=4, n=6, stage1_epochs=3, stage2_epochs=5)
    for method in ALL_METHODS:
        s = PromptJob("r1", method, 2, "test").settings(base)
        assert (s.m, s.n, s.stage1_epochs, s.stage2_epochs, s.seed) == (4, 6, 3, 5, 2), method
    clap, soft, clap_gated, soft_gated = (PromptJob("r1", m, 0, "test").settings(base) for m in (
        "clap", "soft_prompt_mixture", "clap_gated", "soft_prompt_gated"))
    # the soft prompt gets clap's frame-conditioned prompt, frames and optimiser; the gated pair shares the gate
    assert soft.mixture == clap.mixture == clap_gated.mixture and soft.mixture.k > 0
    assert soft.plan_frames == clap.plan_frames == "all"
    assert (soft.lr, soft.batch_size, soft.init_scale) == (clap.lr, clap.batch_size, clap.init_scale)
    assert soft.gate is None and clap.gate is None
    assert soft_gated.gate == clap_gated.gate and clap_gated.gate.threshold == 0.9
    assert PromptJob("r1", "clap_paper", 0, "test").settings(base) == base
    assert METHODS["clap_merged"].merged and METHODS["clap_merged"].changes == METHODS["clap"].changes
    assert ablation_groups()["clap"] == ("clap", "clap_no_stage1", "clap_random_dir")
    assert ("clap_merged", "clap") in scope_pairs() and ("merged", "clap_paper") in scope_pairs()
    with pytest.raises(SettingsError, match="budget"):
        Method("x", "soft_prompt", {"stage2_epochs": 500})
    with pytest.raises(SettingsError, match="unknown settings"):
        Method("x", "soft_prompt", {"prompt_mixture": 4})


def test_a_method_left_from_a_run_over_other_roadblocks_is_flagged_as_not_comparable():
    rows = [{"method": m, "seed": 0, "roadblock_id": rb, "subset": "hard", "ade": 1.0, "n_frames": 1}
            for m, rbs in (("frozen", "abc"), ("clap", "abc"), ("notice", "ab")) for rb in rbs]
    df = pd.DataFrame(rows)
    assert method_means(df)["notice"]["n_roadblocks"] == 2
    (line,) = coverage_warnings(df)
    assert line.startswith("`notice` was evaluated on 2 roadblocks, frozen on 3")


def test_the_report_draws_the_product_method_or_else_a_trained_one():
    from clap.methods.registry import PRODUCT_METHOD, shown_method

    assert shown_method(["frozen", "clap", PRODUCT_METHOD]) == PRODUCT_METHOD
    assert shown_method(["frozen", "clap", "soft_prompt"]) == "soft_prompt"  # the registry's order, not the list's
    assert shown_method(["frozen"]) is None
    assert shown_method(["frozen", "clap"], "clap") == "clap"
    with pytest.raises(ClapError, match="no evaluation rows"):
        shown_method(["frozen", "clap"], "lora")

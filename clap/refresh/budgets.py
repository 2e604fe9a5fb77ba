"""The budgets clap runs at besides the paper's: the smoke-test budgets of `--quick` (they check the wiring, not the
method), defined once for `clap demo`, `clap refresh init` and the tests."""

from __future__ import annotations

from clap.methods.settings import ClapSettings
from clap.planner.pretrain import PlannerSettings
from clap.planner.qwen_settings import QwenPlannerSettings
from clap.planner.train import TrainSettings

QUICK_PLANNER = PlannerSettings(pretrain=TrainSettings(epochs=1), finetune=TrainSettings(epochs=1, hint_rate=0.0))
QUICK_VLM = QwenPlannerSettings(epochs=1)  # one epoch of the trajectory decoder over the frozen VLM's features
QUICK_PROMPTS = ClapSettings(m=4, n=4, stage1_epochs=2, stage2_epochs=2)

"""On a CUDA device the frozen planner reads a frame as it does on the CPU, and a prompt trained there is the same
prompt: a fleet trains on GPUs and vehicles may run CPUs. Needs a GPU (`pytest -m gpu`); CI has none and skips it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from clap.methods.settings import ClapSettings
from clap.train.batching import prepare
from clap.train.recipes import train_method
from tests.fakes.planners import fake_data, random_planner

pytestmark = [pytest.mark.gpu, pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")]
SETTINGS = ClapSettings(m=4, n=3, stage1_epochs=2, stage2_epochs=3, batch_size=8, lr=1e-2)


def trained_on(device: str, recipe: str = "clap_paper"):
    """The readouts of 24 frames and the prompt set ``recipe`` trains on them, on ``device``, returned on the CPU."""
    model = random_planner(frozen=True).to(device)
    data = fake_data(24, seed=2)
    batch = {k: v.to(device) for k, v in model.inputs(data, np.arange(24)).items()}
    challenging = torch.zeros(24, dtype=torch.bool)
    challenging[::3] = True
    future = data.future.clone()
    future[challenging, :, 0] *= 0.3
    inputs = prepare(model, batch, future, challenging, challenging.long())
    with torch.no_grad():
        readout = model.embed(batch).prefix.float().cpu()
    pair = train_method(model, inputs, SETTINGS, recipe)
    return readout, [p.detach().cpu() for p in pair.prompts]


@pytest.mark.parametrize("recipe", ["soft_prompt", "clap_paper"])
def test_a_prompt_trained_on_cuda_is_the_one_the_cpu_trains(recipe):
    cpu_readout, cpu_prompts = trained_on("cpu", recipe)
    gpu_readout, gpu_prompts = trained_on("cuda", recipe)
    torch.testing.assert_close(gpu_readout, cpu_readout, rtol=0, atol=1e-4)
    for a, b in zip(gpu_prompts, cpu_prompts):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-3)  # a few Adam steps apart in float rounding only

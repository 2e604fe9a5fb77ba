"""The world's frames as Qwen-VL inputs: the model's own image processor and tokenizer, one fixed chat template.

Every frame becomes (see ``clap.planner.qwen_vl`` for the layout the adapter reads)::

    [system text] [camera name, vision_start, image pads, vision_end] x 4 cameras      -> prefix
    [one prompt-slot token]                                                           -> prompt slot
    [command, speed, acceleration, history as text, the notice if any, padding] [queries] -> suffix

The four cameras (CAM_F0, CAM_L0, CAM_R0, CAM_B0) are the images the world's loader decoded, at the sizes the
template names: multiples of the vision tower's patch x merge (28 for Qwen2.5-VL, 32 for Qwen3-VL), so the processor
resizes nothing; by default 8 x 16 and 4 x 8 of those units (224x448 and 112x224 for Qwen2.5-VL). The text after the
slot is padded to a fixed number of tokens, so every frame has the same length and a batch needs no padding mask.
"""

from __future__ import annotations

import numpy as np
import torch

from clap.errors import ClapError
from clap.planner.data import PlannerData
from clap.planner.qwen_settings import QwenTemplate
from clap.planner.qwen_vl import PromptTokens

CAMERA_NAMES = ("front", "left", "right", "back")  # CAM_F0, then PlannerData.side's CAM_L0, CAM_R0, CAM_B0
COMMANDS = ("turn left", "go straight", "turn right", "unknown")  # NAVSIM's driving_command 0..3
SLOT_TOKEN, QUERY_TOKEN = "<|clap_prompt|>", "<|traj_query|>"


def notice_text(words: list[str] | None) -> str:
    """The notice as the frame's text carries it ("" without one)."""
    return " Notice: " + " ".join(w.replace("_", " ") for w in words) + "." if words else ""


def suffix_text(command: int, ego: np.ndarray, history: np.ndarray, notice: list[str] | None) -> str:
    """The frame's ego status as text, numbers at fixed widths (``ego``: vx, vy, ax, ay; ``history``: (4, 3))."""
    past = " ".join(f"({x:+06.1f},{y:+05.1f})" for x, y, _ in history)
    return (f"\nCommand: {COMMANDS[int(command)]}. Speed {ego[0]:+05.1f} m/s, lateral {ego[1]:+05.1f} m/s, "
            f"acceleration {ego[2]:+05.1f} m/s2. Past path (m): {past}." + notice_text(notice))


class QwenFrameEncoder:
    """PlannerData rows -> the Qwen-VL batch (input_ids, pixel_values, image_grid_thw, ego)."""

    def __init__(self, image_processor, tokenizer, template: QwenTemplate, tokens: PromptTokens,
                 image_token: str = "<|image_pad|>", vision_start: str = "<|vision_start|>",
                 vision_end: str = "<|vision_end|>") -> None:
        self.image_processor = image_processor
        self.tokenizer = tokenizer
        self.template = template
        self.tokens = tokens
        self.image_token, self.vision_start, self.vision_end = image_token, vision_start, vision_end
        pad = tokenizer.pad_token_id if tokenizer.pad_token_id is not None else tokenizer.eos_token_id
        if pad is None:
            raise ClapError("the tokenizer has neither a pad nor an end-of-text token to pad the template with")
        self.pad_id = int(pad)

    def _ids(self, text: str) -> list[int]:
        return self.tokenizer(text, add_special_tokens=False)["input_ids"]

    def _images(self, data: PlannerData, idx) -> dict[str, torch.Tensor]:
        images = []
        for i in idx:  # frame-major: CAM_F0 then the side cameras, each HWC RGB (the world's images are BGR)
            images.append(data.front[i].permute(1, 2, 0).flip(-1).numpy())
            images += [data.side[i, k].permute(1, 2, 0).flip(-1).numpy() for k in range(data.side.shape[1])]
        out = self.image_processor(images=images, return_tensors="pt")
        return {"pixel_values": out["pixel_values"], "image_grid_thw": out["image_grid_thw"].long()}

    def _prefix_ids(self, grid: torch.Tensor) -> list[int]:
        merge = int(getattr(self.image_processor, "merge_size", 2))
        text = self.template.system + "\n"
        for name, (t, h, w) in zip(CAMERA_NAMES, grid.tolist()):
            n = t * h * w // merge ** 2
            text += f"{name} camera: {self.vision_start}{self.image_token * n}{self.vision_end}\n"
        return self._ids(text)

    def _suffix_ids(self, data: PlannerData, i: int, words: list[str] | None) -> list[int]:
        return self._ids(suffix_text(int(data.command[i]), data.ego[i].numpy(), data.history[i].numpy(), words))

    def longest_suffix(self, data: PlannerData, notices: list[list[str]]) -> int:
        """The most tokens any frame's text after the slot takes, with the longest of ``notices`` (or none)."""
        longest_notice = max(notices, key=lambda w: len(self._ids(notice_text(w))), default=None)
        return max(len(self._suffix_ids(data, i, longest_notice)) for i in range(len(data)))

    def __call__(self, data: PlannerData, idx, notice: list[list[str]] | None = None) -> dict[str, torch.Tensor]:
        if self.template.suffix_tokens is None:
            raise ClapError("the template's suffix_tokens is not sized yet (the decoder's training sizes it)")
        idx = list(np.asarray(idx).reshape(-1))
        images = self._images(data, idx)
        n_images = images["image_grid_thw"].shape[0] // max(len(idx), 1)
        prefix = self._prefix_ids(images["image_grid_thw"][:n_images])
        rows = []
        for j, i in enumerate(idx):
            text = self._suffix_ids(data, i, None if notice is None else notice[j])
            budget = self.template.suffix_tokens
            if len(text) > budget:
                raise ClapError(f"frame {data.tokens[i]}: the text after the prompt slot is {len(text)} tokens, over "
                                f"the template's suffix_tokens={budget} (sized when its decoder was trained)")
            rows.append(prefix + [self.tokens.slot] + text + [self.pad_id] * (budget - len(text))
                        + [self.tokens.query] * self.template.n_queries)
        return {"input_ids": torch.tensor(rows, dtype=torch.long), **images, "ego": data.ego[idx].float()}

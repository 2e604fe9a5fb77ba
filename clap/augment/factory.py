"""Editors from a plain, picklable spec: what tasks and cache keys carry instead of an editor object.

An editor is built once per process and spec (a Qwen pipeline is ~58 GB of weights to load), so every roadblock task
of a run shares it.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Literal

from clap.augment.editor import ImageEditor
from clap.errors import ClapError

EditorKind = Literal["classical", "qwen"]
EDITOR_KINDS: tuple[EditorKind, ...] = ("classical", "qwen")  # the tests' fakes are handed to the stage directly


@dataclass(frozen=True, slots=True)
class EditorSpec:
    kind: EditorKind = "classical"
    model_dir: str | None = None  # qwen: a local diffusers folder of Qwen-Image-Edit
    device: str = "cpu"
    steps: int | None = None  # qwen: denoising steps (None: the editor's default, or the LoRA's)
    lora: str | None = None  # qwen: a Lightning LoRA file
    instructions: str | None = None  # qwen: an edit-instruction file other than prompts/augment.yaml

    def __post_init__(self) -> None:
        if self.kind not in EDITOR_KINDS:
            raise ClapError(f"unknown editor {self.kind!r}; expected one of {', '.join(EDITOR_KINDS)}")
        if self.kind == "qwen" and not self.model_dir:
            raise ClapError("the qwen editor needs --model-dir: a local folder with the Qwen-Image-Edit pipeline "
                            "(no weights can be downloaded)")


_lock = threading.Lock()
_built: dict[EditorSpec, ImageEditor] = {}


def make_editor(spec: EditorSpec) -> ImageEditor:
    with _lock:
        if spec not in _built:
            _built[spec] = _build(spec)
        return _built[spec]


def _build(spec: EditorSpec) -> ImageEditor:
    if spec.kind == "classical":
        from clap.augment.classical import ClassicalEditor

        return ClassicalEditor()
    from clap.augment.instructions import AUGMENT_FILE, load_instructions
    from clap.augment.qwen import QwenImageEditor

    kwargs = {"steps": spec.steps} if spec.steps is not None else {}
    return QwenImageEditor.from_pretrained(spec.model_dir, device=spec.device, lora=spec.lora,
                                           instructions=load_instructions(spec.instructions or AUGMENT_FILE),
                                           **kwargs)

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
# spec -> (what on disk it was built from, the editor): one editor per spec, replaced when its files change
_built: dict[EditorSpec, tuple[tuple[str, ...], ImageEditor]] = {}


def _on_disk(spec: EditorSpec) -> tuple[str, ...]:
    """What decides a built editor besides its spec's text: new weights saved into the same folder, or an edited
    instruction file, must build it again (a worker process outlives many runs)."""
    if spec.kind != "qwen":
        return ()
    from clap.augment.instructions import AUGMENT_FILE
    from clap.augment.qwen import model_digest
    from clap.hashing import file_digest

    return (model_digest(spec.model_dir), file_digest(spec.instructions or AUGMENT_FILE))


def make_editor(spec: EditorSpec) -> ImageEditor:
    stamp = _on_disk(spec)
    with _lock:
        held = _built.get(spec)
        if held is None or held[0] != stamp:
            _built[spec] = (stamp, _build(spec))  # the old editor (and its weights) is let go
        return _built[spec][1]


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

"""Teacher VLMs for the CoT data engine: an OpenAI-compatible chat endpoint, or a local transformers VLM.

A teacher maps ``(system, user_text, images)`` to one reply string. Replies are untrusted: the
engine verifies them with ``lerobot_mobilevla.cot.verify_completion`` before storing anything.
"""

from __future__ import annotations

import base64
import io
import json
import os
import urllib.error
import urllib.request
from dataclasses import dataclass, field
from typing import Protocol

import PIL.Image


class Teacher(Protocol):
    name: str

    def complete(self, system: str, user_text: str, images: list[PIL.Image.Image]) -> str:
        """One reply for one prompt; raises :class:`TeacherError` when the teacher cannot answer."""


class TeacherError(RuntimeError):
    """The teacher did not produce a reply (transport error, HTTP error, empty choice)."""


def png_data_url(image: PIL.Image.Image) -> str:
    """``data:image/png;base64,...`` for an image block of an OpenAI chat message."""
    buf = io.BytesIO()
    image.save(buf, format="PNG")
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


@dataclass
class OpenAIChatTeacher:
    """Any OpenAI-compatible ``/chat/completions`` endpoint (vLLM, transformers serve, hosted APIs).

    The base URL and key are read from the environment variables named by ``base_url_env`` and
    ``api_key_env``; the key is sent as a bearer token and never printed (not in ``repr``, errors, logs).
    """

    model: str
    base_url_env: str = "MOBILEVLA_TEACHER_BASE_URL"
    api_key_env: str = "MOBILEVLA_TEACHER_API_KEY"
    max_tokens: int = 512
    temperature: float = 0.2
    timeout_s: float = 120.0
    base_url: str = field(init=False)
    _api_key: str | None = field(init=False, repr=False)

    def __post_init__(self) -> None:
        base = os.environ.get(self.base_url_env)
        if not base:
            raise ValueError(f"set {self.base_url_env} to the teacher's OpenAI-compatible base URL (…/v1)")
        self.base_url = base.rstrip("/")
        self._api_key = os.environ.get(self.api_key_env)

    @property
    def name(self) -> str:
        return f"openai:{self.model}@{self.base_url}"

    def complete(self, system: str, user_text: str, images: list[PIL.Image.Image]) -> str:
        content = [{"type": "text", "text": user_text}]
        content += [{"type": "image_url", "image_url": {"url": png_data_url(img)}} for img in images]
        body = {"model": self.model, "max_tokens": self.max_tokens, "temperature": self.temperature,
                "messages": [{"role": "system", "content": system}, {"role": "user", "content": content}]}
        headers = {"Content-Type": "application/json"}
        if self._api_key:
            headers["Authorization"] = f"Bearer {self._api_key}"
        request = urllib.request.Request(f"{self.base_url}/chat/completions", data=json.dumps(body).encode(),
                                         headers=headers, method="POST")
        try:
            with urllib.request.urlopen(request, timeout=self.timeout_s) as response:
                payload = json.loads(response.read().decode("utf-8"))
        except urllib.error.HTTPError as exc:
            raise TeacherError(f"HTTP {exc.code} from {self.base_url}/chat/completions") from None
        except (urllib.error.URLError, TimeoutError, OSError) as exc:
            raise TeacherError(f"cannot reach {self.base_url} ({type(exc).__name__})") from None
        except (json.JSONDecodeError, UnicodeDecodeError):
            raise TeacherError(f"{self.base_url} returned a body that is not JSON") from None
        try:
            text = payload["choices"][0]["message"]["content"]
        except (KeyError, IndexError, TypeError):
            raise TeacherError("reply has no choices[0].message.content") from None
        if not isinstance(text, str) or not text.strip():
            raise TeacherError("empty reply")
        return text


@dataclass
class TransformersTeacher:
    """A local image-text-to-text model loaded with transformers (no download, no remote code)."""

    model_path: str
    max_new_tokens: int = 512
    _processor: object = field(init=False, repr=False, default=None)
    _model: object = field(init=False, repr=False, default=None)

    @property
    def name(self) -> str:
        return f"transformers:{self.model_path}"

    def _load(self) -> None:
        from transformers import AutoModelForImageTextToText, AutoProcessor

        self._processor = AutoProcessor.from_pretrained(self.model_path, local_files_only=True, trust_remote_code=False)
        self._model = AutoModelForImageTextToText.from_pretrained(self.model_path, local_files_only=True,
                                                                  trust_remote_code=False, use_safetensors=True)
        self._model.eval()

    def complete(self, system: str, user_text: str, images: list[PIL.Image.Image]) -> str:
        import torch

        if self._model is None:
            self._load()
        content = [{"type": "image", "image": img} for img in images] + [{"type": "text", "text": user_text}]
        messages = [{"role": "system", "content": [{"type": "text", "text": system}]},
                    {"role": "user", "content": content}]
        inputs = self._processor.apply_chat_template(messages, add_generation_prompt=True, tokenize=True,
                                                     return_dict=True, return_tensors="pt")
        with torch.no_grad():
            out = self._model.generate(**inputs, max_new_tokens=self.max_new_tokens, do_sample=False)
        text = self._processor.decode(out[0, inputs["input_ids"].shape[1]:], skip_special_tokens=True)
        if not text.strip():
            raise TeacherError("empty reply")
        return text

"""Gemini stage discovery: the paper's video-driven workflow through the ``google-genai`` SDK.

Upload the demonstration videos once, send the appendix's system and user prompts, ask for
JSON, build a :class:`StageDictionary`, run the QC filters and re-prompt in the same
conversation with every failure until the answer is clean or ``max_attempts`` is spent. This
backend needs an API key and a network; ``--backend offline`` (the default) needs neither.
Importing this module imports no SDK and opens no connection.
"""

from __future__ import annotations

import json
import mimetypes
import os
import re
import time
from pathlib import Path

from evovla_sb3.errors import EvoVLAError
from evovla_sb3.extras import require
from evovla_sb3.stages.dictionary import StageDictionary, StageDictionaryError, from_json
from evovla_sb3.stages.qc import check_dictionary

DEFAULT_MODEL = "gemini-2.5-pro"
API_KEY_VARS = ("GOOGLE_API_KEY", "GEMINI_API_KEY")

SYSTEM_PROMPT = """\
You are an embodied manipulation stage decomposition expert. You watch several demonstration \
videos of one robot manipulation task, align them across videos, and decide yourself how many \
stages the task has. Rules:
1. Output must be structured, machine-readable and reproducible: a single JSON object that \
follows the requested schema exactly, with no prose and no Markdown.
2. Stage semantics must rely on executable spatial, contact and relative-pose predicates that \
can be checked from the scene geometry (distances, heights, alignment errors, gripper opening, \
contact or no contact), quantified where possible, e.g. "end-effector alignment error < 1 cm / \
5 deg", "lift height > 2 cm".
3. Avoid fragile appearance features: never describe objects or states by colour, texture, \
shininess or lighting; refer to objects by role and geometry (target cube, base block, bar).
"""

USER_PROMPT_TEMPLATE = """\
Task name: {task_name}
Task description: {task_description}

The {num_videos} attached videos are demonstrations of this same task; they differ in initial \
end-effector pose, object placement and camera viewpoint.

Instructions:
1. Cross-video adaptive stage segmentation: align the repeated manipulation patterns across \
all videos and choose the minimal-sufficient set of stages. Prefer merging adjacent \
micro-adjustments over per-video overfitting.
2. Unified stage ids: stage_0, stage_1, ... must mean the same stage in every video, in task \
order, with no temporal gaps between consecutive stages.
3. For each stage give three mutually exclusive predicates (no state may satisfy two of them):
   - "positive": the must-satisfy spatial/contact/relative-pose conditions when the stage is \
completed, quantifiable, e.g. "gripper closed and contacts target; object center height \
> 2 cm; alignment error < 1 cm / 5 deg";
   - "hard_negative": a near miss that differs from the positive in one predicate, e.g. \
"gripping but not contacting target", "grasping non-target", "insufficient lift height", \
"pose alignment off by > 5 deg";
   - "negative": a clearly failed condition, e.g. far from all objects, misaligned, no \
contact, reverse motion.
   Use geometry and contact only; never colours or textures.
4. Self-check before answering: no conflicting or overlapping predicates, no temporal gaps, no \
appearance-based descriptions, no placeholder or TODO text, num_stages equal to the number of \
triplets.

Output exactly this JSON schema:
{{
  "task_name": "{task_name}",
  "task_description": "<one-line task description>",
  "num_stages": <K>,
  "triplets": {{
    "stage_0": {{"positive": "...", "negative": "...", "hard_negative": "..."}},
    "...": "...",
    "stage_<K-1>": {{"positive": "...", "negative": "...", "hard_negative": "..."}}
  }}
}}
"""

REPROMPT_TEMPLATE = """\
Your previous answer failed these automatic checks:
{failures}
Fix every item (replace colour or texture mentions with spatial or contact relations, make \
positive, hard_negative and negative mutually exclusive, remove placeholders) and return the \
corrected full JSON dictionary: all stages, the same schema, no prose.
"""

_FENCE = re.compile(r"^\s*```(?:json|JSON)?\s*\n?(.*?)\n?\s*```\s*$", re.DOTALL)


class GeminiDiscoveryError(EvoVLAError, RuntimeError):
    """Gemini gave no QC-clean dictionary within ``max_attempts``; ``problems`` lists why."""

    def __init__(self, message: str, problems: list[str] | None = None, attempts: int = 0):
        self.problems, self.attempts = list(problems or []), attempts
        lines = "".join(f"\n  - {p}" for p in self.problems)
        super().__init__(message + lines)


class GeminiUploadError(GeminiDiscoveryError):
    """An uploaded video ended in the FAILED state or did not become ACTIVE in time."""


class MissingAPIKeyError(EvoVLAError, RuntimeError):
    """No Gemini API key in the environment (and no client given)."""


class MissingVideoError(EvoVLAError, FileNotFoundError):
    """No demonstration videos given, or a video path that does not exist."""


def build_user_prompt(task_name: str, task_description: str, num_videos: int) -> str:
    """Fill :data:`USER_PROMPT_TEMPLATE` for one task."""
    return USER_PROMPT_TEMPLATE.format(
        task_name=task_name, task_description=task_description, num_videos=num_videos
    )


def make_client():
    """Build a ``genai.Client`` from ``GOOGLE_API_KEY`` or ``GEMINI_API_KEY`` (in that order)."""
    key = next((os.environ[v] for v in API_KEY_VARS if os.environ.get(v)), None)
    if key is None:
        raise MissingAPIKeyError(
            "the gemini backend needs an API key: set GEMINI_API_KEY or GOOGLE_API_KEY, or use "
            "--backend offline (the default, which needs no key and no network)"
        )
    genai = require("google.genai", extra="gemini", feature="the gemini stage backend")
    return genai.Client(api_key=key)


def parse_response_json(text: str | None) -> dict:
    """Parse the model's answer as JSON, stripping a Markdown code fence if present."""
    if not text or not text.strip():
        raise ValueError("the model returned no text")
    match = _FENCE.match(text)
    body = match.group(1) if match else text
    try:
        return json.loads(body)
    except json.JSONDecodeError as err:
        raise ValueError(
            f"invalid JSON at line {err.lineno}, column {err.colno}: {err.msg}"
        ) from err


def _state_name(state) -> str:
    return str(getattr(state, "value", state) or "STATE_UNSPECIFIED").upper()


class GeminiStageDiscovery:
    """The paper's Gemini prompt pipeline with automatic QC and bounded re-prompting.

    Args:
        client: anything with the ``files`` and ``models`` attributes of ``genai.Client``;
            ``None`` builds one from the environment (:func:`make_client`).
        model: Gemini model id.
        max_attempts: total requests (first prompt plus re-prompts), at least 1.
        temperature: sampling temperature.
        upload_timeout_s: how long to wait for each uploaded video to become ACTIVE.
        poll_interval_s: pause between upload state checks.
        min_stage_length: passed to :func:`check_dictionary`.
    """

    def __init__(
        self,
        client=None,
        model: str = DEFAULT_MODEL,
        max_attempts: int = 3,
        temperature: float = 0.2,
        upload_timeout_s: float = 300.0,
        poll_interval_s: float = 2.0,
        min_stage_length: int = 6,
    ):
        if max_attempts < 1:
            raise ValueError(f"max_attempts must be >= 1, got {max_attempts}")
        self.client = client if client is not None else make_client()
        self.model, self.max_attempts, self.temperature = model, max_attempts, temperature
        self.upload_timeout_s, self.poll_interval_s = upload_timeout_s, poll_interval_s
        self.min_stage_length = min_stage_length

    def upload(self, path: Path):
        """Upload one video and wait (bounded) until its state is ACTIVE."""
        file = self.client.files.upload(file=str(path))
        deadline = time.monotonic() + self.upload_timeout_s
        while True:
            state = _state_name(file.state)
            if state == "ACTIVE":
                return file
            if state == "FAILED":
                reason = getattr(getattr(file, "error", None), "message", None) or "no reason"
                raise GeminiUploadError(f"upload of {path} ({file.name}) FAILED: {reason}")
            if time.monotonic() >= deadline:
                raise GeminiUploadError(
                    f"upload of {path} ({file.name}) still {state} after "
                    f"{self.upload_timeout_s:g} s; raise upload_timeout_s or retry"
                )
            time.sleep(self.poll_interval_s)
            file = self.client.files.get(name=file.name)

    def discover(
        self, task_name: str, task_description: str, videos: list[Path]
    ) -> StageDictionary:
        """Upload ``videos``, prompt Gemini, QC and re-prompt; return a QC-clean dictionary.

        The returned dictionary keeps ``task_name`` as given. Raises :class:`MissingVideoError`,
        :class:`GeminiUploadError` or :class:`GeminiDiscoveryError`.
        """
        from google.genai import types

        paths = [Path(v) for v in videos]
        if not paths:
            raise MissingVideoError("no demonstration videos given; pass at least one video file")
        for path in paths:
            if not path.is_file():
                raise MissingVideoError(f"demonstration video not found: {path}")
        parts = []
        for path in paths:
            file = self.upload(path)
            mime = file.mime_type or mimetypes.guess_type(path.name)[0] or "video/mp4"
            parts.append(types.Part.from_uri(file_uri=file.uri, mime_type=mime))
        prompt = build_user_prompt(task_name, task_description, len(paths))
        contents = [types.Content(role="user", parts=[*parts, types.Part.from_text(text=prompt)])]
        config = types.GenerateContentConfig(
            system_instruction=SYSTEM_PROMPT,
            response_mime_type="application/json",
            temperature=self.temperature,
        )
        failures: list[str] = []
        for _ in range(self.max_attempts):
            response = self.client.models.generate_content(
                model=self.model, contents=list(contents), config=config
            )
            text = response.text
            try:
                dictionary = from_json(parse_response_json(text))
                failures = [str(p) for p in check_dictionary(dictionary, self.min_stage_length)]
            except (ValueError, StageDictionaryError) as err:
                failures = [str(err)]
            if not failures:
                dictionary.task_name = task_name
                return dictionary
            if text and text.strip():  # an empty answer is simply asked again
                reprompt = REPROMPT_TEMPLATE.format(failures="\n".join(f"- {f}" for f in failures))
                contents += [
                    types.Content(role="model", parts=[types.Part.from_text(text=text)]),
                    types.Content(role="user", parts=[types.Part.from_text(text=reprompt)]),
                ]
        raise GeminiDiscoveryError(
            f"{self.model} gave no QC-clean stage dictionary for '{task_name}' in "
            f"{self.max_attempts} attempts; last failures:",
            failures,
            self.max_attempts,
        )


def discover_with_gemini(
    task_name: str, task_description: str, videos: list[Path], client=None, **kw
) -> StageDictionary:
    """One-call form of :meth:`GeminiStageDiscovery.discover` (``kw`` go to the constructor)."""
    return GeminiStageDiscovery(client=client, **kw).discover(task_name, task_description, videos)

"""Gemini stage discovery against a fake client and recorded responses (never the network)."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import pytest
from google.genai import types

from evovla_sb3.errors import EvoVLAError
from evovla_sb3.stages.dictionary import from_json
from evovla_sb3.stages.gemini import (
    SYSTEM_PROMPT,
    GeminiDiscoveryError,
    GeminiStageDiscovery,
    GeminiUploadError,
    MissingAPIKeyError,
    MissingVideoError,
    build_user_prompt,
    discover_with_gemini,
    make_client,
)
from evovla_sb3.stages.qc import check_dictionary

DATA = Path(__file__).parent / "data" / "gemini"
FIRST = (DATA / "stack_first_attempt.json").read_text()
FIXED = (DATA / "stack_fixed.json").read_text()
TRUNCATED = (DATA / "stack_truncated.txt").read_text()
DESCRIPTION = "Stack the cubes into a tower"


class FakeFiles:
    """``client.files``: each upload walks through ``states``; records every call."""

    def __init__(self, states=("ACTIVE",), error=None):
        self.states, self.error = list(states), error
        self.uploads, self.gets, self._pending = [], [], {}

    def _file(self, name):
        state = self._pending[name].pop(0)
        error = types.FileStatus(message=self.error) if state == "FAILED" else None
        uri = f"https://fake.invalid/v1beta/{name}"
        return types.File(name=name, uri=uri, mime_type="video/mp4", state=state, error=error)

    def upload(self, *, file, config=None):
        self.uploads.append(file)
        name = f"files/video{len(self.uploads)}"
        self._pending[name] = list(self.states)
        return self._file(name)

    def get(self, *, name, config=None):
        self.gets.append(name)
        return self._file(name)


class FakeModels:
    """``client.models``: returns the recorded texts in order; records every request."""

    def __init__(self, texts):
        self.texts, self.calls = list(texts), []

    def generate_content(self, *, model, contents, config=None):
        self.calls.append(SimpleNamespace(model=model, contents=contents, config=config))
        return SimpleNamespace(text=self.texts[min(len(self.calls), len(self.texts)) - 1])


class FakeClient:
    def __init__(self, texts, states=("ACTIVE",), error=None):
        self.files, self.models = FakeFiles(states, error), FakeModels(texts)


@pytest.fixture
def videos(tmp_path) -> list[Path]:
    paths = [tmp_path / f"demo_{i}.mp4" for i in range(3)]
    for p in paths:
        p.write_bytes(b"\x00\x00\x00\x18ftypmp42")
    return paths


def _text(content) -> str:
    return "".join(p.text or "" for p in content.parts)


def _discovery(client, **kw):
    return GeminiStageDiscovery(client=client, poll_interval_s=0.0, **kw)


def test_recorded_responses_fail_and_pass_qc():
    first = [str(p) for p in check_dictionary(from_json(json.loads(FIRST)))]
    assert any("'red'" in p for p in first) and any("'shiny'" in p for p in first)
    assert any("stage_1 positive/negative" in p for p in first)
    assert check_dictionary(from_json(json.loads(FIXED))) == []


def test_happy_path_after_one_reprompt(videos):
    client = FakeClient([FIRST, FIXED])
    result = _discovery(client).discover("stack", DESCRIPTION, videos)

    assert check_dictionary(result) == [] and result.num_stages == 4
    assert result.task_name == "stack"
    assert client.files.uploads == [str(v) for v in videos]  # uploaded once, not per attempt
    calls = client.models.calls
    assert len(calls) == 2 and all(c.model == "gemini-2.5-pro" for c in calls)
    for call in calls:
        assert call.config.system_instruction == SYSTEM_PROMPT
        assert call.config.response_mime_type == "application/json"
        assert call.config.temperature == pytest.approx(0.2)
    first_turn = calls[0].contents[0]
    assert first_turn.role == "user" and len(calls[0].contents) == 1
    uris = [p.file_data.file_uri for p in first_turn.parts if p.file_data]
    assert uris == [f"https://fake.invalid/v1beta/files/video{i}" for i in (1, 2, 3)]
    assert all(p.file_data.mime_type == "video/mp4" for p in first_turn.parts if p.file_data)
    assert _text(first_turn) == build_user_prompt("stack", DESCRIPTION, 3)

    second = calls[1].contents
    assert [c.role for c in second] == ["user", "model", "user"]
    assert second[0] == first_turn and _text(second[1]) == FIRST
    problems = [str(p) for p in check_dictionary(from_json(json.loads(FIRST)))]
    assert problems and all(p in _text(second[2]) for p in problems)
    assert "corrected full JSON" in _text(second[2])


def test_invalid_json_then_fenced_good_answer(videos):
    client = FakeClient([TRUNCATED, f"```json\n{FIXED}\n```"])
    result = discover_with_gemini("stack", DESCRIPTION, videos, client=client, poll_interval_s=0)
    assert check_dictionary(result) == []
    reprompt = _text(client.models.calls[1].contents[2])
    assert "invalid JSON at line" in reprompt


def test_schema_error_is_reprompted(videos):
    bad = json.loads(FIXED)
    bad["num_stages"] = 5
    client = FakeClient([json.dumps(bad), FIXED])
    _discovery(client).discover("stack", DESCRIPTION, videos)
    assert "num_stages" in _text(client.models.calls[1].contents[2])


def test_empty_answer_is_asked_again_without_new_turns(videos):
    client = FakeClient(["", FIXED])
    _discovery(client).discover("stack", DESCRIPTION, videos)
    assert len(client.models.calls) == 2 and len(client.models.calls[1].contents) == 1


def test_bounded_retries_raise_with_problems(videos):
    client = FakeClient([FIRST])
    with pytest.raises(GeminiDiscoveryError) as info:
        _discovery(client, max_attempts=3).discover("stack", DESCRIPTION, videos)
    err = info.value
    assert isinstance(err, EvoVLAError) and err.attempts == 3
    assert len(client.models.calls) == 3
    assert len(client.models.calls[-1].contents) == 5  # user, (model, user) x 2
    expected = [str(p) for p in check_dictionary(from_json(json.loads(FIRST)))]
    assert err.problems == expected
    assert all(p in str(err) for p in expected) and "3 attempts" in str(err)


def test_missing_api_key(monkeypatch):
    monkeypatch.delenv("GEMINI_API_KEY", raising=False)
    monkeypatch.delenv("GOOGLE_API_KEY", raising=False)
    with pytest.raises(MissingAPIKeyError) as info:
        GeminiStageDiscovery()
    message = str(info.value)
    assert "GEMINI_API_KEY" in message and "GOOGLE_API_KEY" in message
    assert "--backend offline" in message
    assert isinstance(info.value, EvoVLAError)


def test_client_from_env_key_builds_without_network(monkeypatch):
    monkeypatch.delenv("GOOGLE_API_KEY", raising=False)
    monkeypatch.setenv("GEMINI_API_KEY", "test-key-not-real")
    client = make_client()  # constructing a genai.Client sends no request
    assert hasattr(client, "files") and hasattr(client, "models")


def test_upload_polls_until_active(videos):
    client = FakeClient([FIXED], states=["PROCESSING", types.FileState.PROCESSING, "ACTIVE"])
    _discovery(client).discover("stack", DESCRIPTION, videos[:1])
    assert client.files.gets == ["files/video1", "files/video1"]


def test_upload_failed_state_raises(videos):
    client = FakeClient([FIXED], states=["PROCESSING", "FAILED"], error="unsupported codec")
    with pytest.raises(GeminiUploadError) as info:
        _discovery(client).discover("stack", DESCRIPTION, videos)
    assert str(videos[0]) in str(info.value) and "unsupported codec" in str(info.value)
    assert "FAILED" in str(info.value) and client.models.calls == []


def test_upload_timeout_raises(videos):
    client = FakeClient([FIXED], states=["PROCESSING"] * 10)
    with pytest.raises(GeminiUploadError, match="still PROCESSING"):
        _discovery(client, upload_timeout_s=0.0).discover("stack", DESCRIPTION, videos)


def test_missing_videos(videos, tmp_path):
    client = FakeClient([FIXED])
    with pytest.raises(MissingVideoError, match="no demonstration videos"):
        _discovery(client).discover("stack", DESCRIPTION, [])
    missing = tmp_path / "nope.mp4"
    with pytest.raises(MissingVideoError) as info:
        _discovery(client).discover("stack", DESCRIPTION, [*videos, missing])
    assert str(missing) in str(info.value) and isinstance(info.value, EvoVLAError)
    assert client.files.uploads == []


def test_user_prompt_template():
    prompt = build_user_prompt("stack", DESCRIPTION, 10)
    assert DESCRIPTION in prompt and "The 10 attached videos" in prompt
    assert '"task_name": "stack"' in prompt and '"triplets": {' in prompt
    for word in ("minimal-sufficient", "hard_negative", "mutually exclusive", "Self-check"):
        assert word in prompt
    assert "colour" in SYSTEM_PROMPT and "stage decomposition expert" in SYSTEM_PROMPT


def test_real_sdk_serializes_request(videos, monkeypatch):
    """The real ``genai.Client.models`` builds the request; only its transport is stubbed."""
    from google import genai

    real = genai.Client(api_key="test-key-not-real")
    sent = []

    def request(method, path, request_dict, http_options=None):
        sent.append((method, path, request_dict))
        body = {"candidates": [{"content": {"role": "model", "parts": [{"text": FIXED}]}}]}
        return SimpleNamespace(body=json.dumps(body), headers={})

    monkeypatch.setattr(real.models._api_client, "request", request)
    client = SimpleNamespace(files=FakeFiles(), models=real.models)
    result = _discovery(client).discover("stack", DESCRIPTION, videos[:2])
    assert check_dictionary(result) == []
    (method, path, req) = sent[0]
    assert method == "post" and path == "models/gemini-2.5-pro:generateContent"
    assert req["systemInstruction"]["parts"][0]["text"] == SYSTEM_PROMPT
    assert req["generationConfig"]["responseMimeType"] == "application/json"
    parts = req["contents"][0]["parts"]
    data = [p["fileData"] for p in parts[:2]]  # inner keys stay snake_case at this layer
    assert [d.get("fileUri", d.get("file_uri")) for d in data] == [
        "https://fake.invalid/v1beta/files/video1",
        "https://fake.invalid/v1beta/files/video2",
    ]
    assert parts[2]["text"] == build_user_prompt("stack", DESCRIPTION, 2)

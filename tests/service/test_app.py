"""The application's own switches (service/app.py): FastAPI's native OpenTelemetry."""

from __future__ import annotations

import pytest
from opentelemetry import trace


class RecordingTracerProvider(trace.TracerProvider):
    """A configured global provider (neither the API's deferred one nor a no-op) that
    records the tracers asked of it."""

    def __init__(self) -> None:
        self.tracers: list[str] = []

    def get_tracer(self, instrumenting_module_name: str, *args, **kwargs) -> trace.Tracer:
        self.tracers.append(instrumenting_module_name)
        return trace.NoOpTracer()


@pytest.fixture
def provider(monkeypatch) -> RecordingTracerProvider:
    """A recording provider as the process's global one, for this test only."""
    recording = RecordingTracerProvider()
    monkeypatch.setattr(trace, "get_tracer_provider", lambda: recording)
    return recording


def test_requests_are_not_traced_unless_asked_for(make_client, provider) -> None:
    client = make_client()
    assert client.get("/healthz").status_code == 200
    assert provider.tracers == []


def test_opentelemetry_setting_traces_requests_through_the_global_provider(
        make_client, provider) -> None:
    client = make_client(opentelemetry=True)
    assert client.get("/healthz").status_code == 200
    assert provider.tracers, "a request was answered without asking the provider for a tracer"

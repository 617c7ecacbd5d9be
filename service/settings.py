"""Service configuration from the environment (prefix ``CROWDPATH_``) or explicit values."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    """Every knob of the service; build one explicitly (``Settings(...)``) in tests."""

    model_config = SettingsConfigDict(env_prefix="CROWDPATH_", frozen=True, extra="ignore")

    data_dir: Path = Field(Path("data"), description="Directory of the SQLite store.")
    cache_bytes: int = Field(1 << 30, ge=0, description="Memory for roadmaps, arc costs, trees.")
    field_cache_bytes: int = Field(256 << 20, ge=0, description="Memory for decoded fields.")
    workers: int = Field(1, ge=1, le=64, description="uvicorn worker processes (each has "
                         "its own caches).")
    build_threads: int = Field(2, ge=1, le=64, description="Threads for background roadmap "
                               "builds.")
    integration_threads: int = Field(2, ge=1, le=64, description="Threads per cost integration.")
    log_level: str = Field("info", description="uvicorn log level.")
    max_body_bytes: int = Field(64 << 20, ge=1024, description="Largest request body.")
    max_grid_cells: int = Field(4_000_000, ge=4, description="Largest grid (nx * ny).")
    max_obstacle_vertices: int = Field(200_000, ge=3, description="Most obstacle vertices.")
    max_samples: int = Field(200_000, ge=2, description="Largest roadmap (samples).")
    default_samples: int = Field(5000, ge=2, description="Roadmap samples when not given.")
    max_batch: int = Field(1000, ge=1, description="Most pairs in one batch of plans.")
    max_matrix_cells: int = Field(40_000, ge=1, description="Most starts x goals in a matrix.")
    max_points: int = Field(100_000, ge=1, description="Most points in one point query.")
    max_tracks: int = Field(100_000, ge=1, description="Most tracks in one estimate.")
    max_page: int = Field(200, ge=1, description="Largest page of a listing.")
    demo: bool = Field(False, description="Preload the paper's scenarios as fields at start.")

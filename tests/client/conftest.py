"""Fixtures of the client tests (helpers in client_helpers.py)."""

from __future__ import annotations

from pathlib import Path
from typing import Iterator

import numpy as np
import pytest
from PIL import Image

from mu_client import PlannerClient

from client_helpers import CAVE_PNG, CAVE_YAML, Service, ready


@pytest.fixture(scope="session")
def split_png(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 12x20 map cut in two by a wall at column 10."""
    img = np.full((12, 20), 255, np.uint8)
    img[:, 10] = 0
    path = tmp_path_factory.mktemp("maps") / "split.png"
    Image.fromarray(img).save(path)
    return path


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory, split_png: Path) -> Iterator[Service]:
    """One service for a test module: ``cave`` (read-only by convention), ``work`` and
    ``fleet`` (updated by tests), ``lt`` (the load test's), ``split`` (two regions)."""
    tmp = tmp_path_factory.mktemp("svc")
    # "lt" by a path relative to the service's working directory, as a user types it
    svc = Service(tmp, [str(CAVE_PNG), f"work={CAVE_PNG}", f"fleet={CAVE_PNG}", "lt=maps/cave.png",
                        f"split={split_png}"], "--workers", "2")
    c = ready(svc)
    c.close()
    yield svc
    assert svc.stop() == 0, svc.output()


@pytest.fixture
def client(service: Service) -> Iterator[PlannerClient]:
    c = ready(service)
    yield c
    c.close()


@pytest.fixture(scope="session")
def cave_grid() -> np.ndarray:
    from mu_client.grids import load_grid

    return load_grid(CAVE_YAML)



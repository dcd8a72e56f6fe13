"""Fixtures shared by the service tests: the cave map and its planner, once per module."""

from __future__ import annotations

import pytest

from mu_service.planner import GridMap, Planner

from svc_helpers import CAVE


@pytest.fixture(scope="module")
def cave():
    return GridMap.load(CAVE)


@pytest.fixture(scope="module")
def cave_planner(cave):
    return Planner(cave)

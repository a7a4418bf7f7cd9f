"""Shared set-up of the pytest-benchmark files: the ``benchmarks`` folder on ``sys.path`` and
the ``size`` / ``volume`` fixtures (noisy (1, 192, H, W) volumes of :data:`_volumes.SIZES`;
a file may define its own)."""

import os
import sys

import pytest

sys.path.insert(0, os.path.dirname(__file__))

from _volumes import SIZES, noisy_volume


@pytest.fixture(scope="module", params=sorted(SIZES))
def size(request):
    return request.param


@pytest.fixture(scope="module")
def volume(size):
    return noisy_volume(1, 192, *SIZES[size])

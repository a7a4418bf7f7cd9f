"""The docstring examples of the target family's modules run and print what they show."""

from __future__ import annotations

import doctest
import importlib

import pytest
import torch

MODULES = ["midas_loss.adl", "midas_loss.distillation", "midas_loss.distribution_ce", "midas_loss.online"]


@pytest.mark.parametrize("name", MODULES)
def test_examples(name: str) -> None:
    result = doctest.testmod(importlib.import_module(name), extraglobs={"torch": torch, "nn": torch.nn})
    assert result.attempted > 0 and result.failed == 0, result

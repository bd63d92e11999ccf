"""Shared tiny-model fixtures for the model tests (random init, offline)."""

from __future__ import annotations

import pytest
import torch

from lerobot_mobilevla.model import MobileVLAModel, load_tiny_tokenizer, tiny


@pytest.fixture(scope="session")
def tokenizer():
    return load_tiny_tokenizer()


@pytest.fixture()
def cfg():
    return tiny()


@pytest.fixture()
def model(cfg):
    torch.manual_seed(0)
    return MobileVLAModel(cfg)


"""Shared fixtures."""

import pytest
from rowdata import make_rows


@pytest.fixture
def rows():
    return make_rows(2000, 6, seed=1)

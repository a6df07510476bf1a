import pytest

from piezod.params import load_preset


@pytest.fixture(scope="session")
def pk4():
    return load_preset("pk4fyc2")


@pytest.fixture(scope="session")
def paper():
    return load_preset("paper")

"""``switch_interval_us``: while a service runs, a thread running Python hands the interpreter lock to a waiting one
after that long (``sys.setswitchinterval``); the process's interval is restored when the service stops."""

from __future__ import annotations

import sys

import pytest
from pydantic import ValidationError

from glfeat_service import Settings

from .conftest import encode, make_image, serve

PNG = {"content-type": "image/png"}


@pytest.fixture
def python_default_interval():
    before = sys.getswitchinterval()
    sys.setswitchinterval(0.005)
    yield 0.005
    sys.setswitchinterval(before)


def test_the_service_shortens_the_switch_interval_to_20_us_and_restores_it(python_default_interval):
    with serve(Settings(max_delay_ms=1.0)) as client:
        assert sys.getswitchinterval() == pytest.approx(20e-6)
        assert client.post("/extract", content=encode(make_image(64, 48)), headers=PNG).status_code == 200
    assert sys.getswitchinterval() == pytest.approx(python_default_interval)


def test_the_switch_interval_is_a_setting(python_default_interval):
    sys.setswitchinterval(0.001)
    with serve(Settings(max_delay_ms=1.0, switch_interval_us=5000)):
        assert sys.getswitchinterval() == pytest.approx(0.005)
    assert sys.getswitchinterval() == pytest.approx(0.001)


@pytest.mark.parametrize("value", [0, 0.5, 2_000_000])
def test_a_switch_interval_out_of_range_is_refused(value):
    with pytest.raises(ValidationError, match="switch_interval_us"):
        Settings(switch_interval_us=value)

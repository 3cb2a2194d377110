"""hcp.config: per-thread settings, nesting, restoring, and the route of CPU tensors."""

from __future__ import annotations

import threading

import numpy as np
import pytest

import hcp
from hcp.config import CPU_TENSOR_ROUTES, config_context, get_config, set_config


def test_defaults_and_a_copy():
    assert get_config() == {"cpu_tensors": "numpy"}
    got = get_config()
    got["cpu_tensors"] = "torch"
    assert get_config()["cpu_tensors"] == "numpy"
    assert CPU_TENSOR_ROUTES == ("numpy", "torch")
    assert hcp.config_context is config_context and hcp.set_config is set_config


def test_contexts_nest_and_restore_even_on_errors():
    with config_context(cpu_tensors="torch"):
        assert get_config()["cpu_tensors"] == "torch"
        with config_context(cpu_tensors="numpy"):
            assert get_config()["cpu_tensors"] == "numpy"
            with config_context():  # None: unchanged
                assert get_config()["cpu_tensors"] == "numpy"
        assert get_config()["cpu_tensors"] == "torch"
        with pytest.raises(RuntimeError, match="inside"):
            with config_context(cpu_tensors="numpy"):
                raise RuntimeError("inside")
        assert get_config()["cpu_tensors"] == "torch"
        set_config(cpu_tensors="numpy")  # a set_config inside a context ends with it
    assert get_config()["cpu_tensors"] == "numpy"


@pytest.mark.parametrize("value", ["gpu", "", 1, True])
def test_bad_values_are_refused_and_change_nothing(value):
    with pytest.raises(ValueError, match="cpu_tensors: expected one of"):
        set_config(cpu_tensors=value)
    with pytest.raises(ValueError, match="cpu_tensors"):
        with config_context(cpu_tensors=value):
            pass  # pragma: no cover - never entered
    assert get_config()["cpu_tensors"] == "numpy"


def test_threads_have_their_own_settings():
    barrier = threading.Barrier(2)
    seen: dict[str, list[str]] = {}

    def worker(name: str, route: str) -> None:
        seen[name] = [get_config()["cpu_tensors"]]  # a new thread starts from the defaults
        with config_context(cpu_tensors=route):
            barrier.wait()  # both threads inside their own context at once
            seen[name].append(get_config()["cpu_tensors"])
            barrier.wait()
        seen[name].append(get_config()["cpu_tensors"])

    with config_context(cpu_tensors="torch"):
        threads = [threading.Thread(target=worker, args=("a", "torch")),
                   threading.Thread(target=worker, args=("b", "numpy"))]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
        assert get_config()["cpu_tensors"] == "torch"
    assert seen == {"a": ["numpy", "torch", "numpy"], "b": ["numpy", "numpy", "numpy"]}


def test_the_setting_routes_cpu_tensors_with_the_same_sets():
    torch = pytest.importorskip("torch")
    from hcp._array_api import host_view

    rng = np.random.default_rng(4)
    P = rng.dirichlet(np.ones(4), size=600).astype(np.float32)
    y = rng.choice(4, size=600)
    tensor = torch.from_numpy(P)
    assert host_view(tensor) is not None
    with config_context(cpu_tensors="torch"):
        assert host_view(tensor) is None
        model = hcp.ClassConditionalConformalClassifier(alpha=0.2).fit(tensor[:300],
                                                                       torch.from_numpy(y[:300]))
        on_device = model.predict_set(tensor[300:])
    reference = hcp.ClassConditionalConformalClassifier(alpha=0.2).fit(P[:300], y[:300])
    assert model.to_json() == reference.to_json()
    np.testing.assert_array_equal(on_device.numpy(), reference.predict_set(P[300:]))
    np.testing.assert_array_equal(model.predict_set(tensor[300:]).numpy(),
                                  reference.predict_set(P[300:]))

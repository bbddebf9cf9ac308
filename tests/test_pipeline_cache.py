"""Step keys and the on-disk cache."""
import numpy as np

from cortexflow.pipeline import Cache, hash_key


def test_keys_follow_content(tmp_path):
    a = np.arange(6.0)
    assert hash_key("s", {"x": 1, "y": a}) == hash_key("s", {"y": a.copy(), "x": 1})
    assert hash_key("s", a) != hash_key("s", a + 1e-12)
    assert hash_key("s", a) != hash_key("s", a.reshape(2, 3))
    f = tmp_path / "input.npy"
    f.write_bytes(b"one")
    k1 = hash_key("s", f)
    f.write_bytes(b"two")
    assert hash_key("s", f) != k1


def test_store_load_and_compute_once(tmp_path):
    cache = Cache(tmp_path / "c")
    calls = []

    def compute():
        calls.append(1)
        return {"a": np.arange(3), "b": np.eye(2)}

    first, hit1 = cache.get_or_compute("step", "k" * 40, compute)
    second, hit2 = cache.get_or_compute("step", "k" * 40, compute)
    assert (hit1, hit2) == (False, True) and len(calls) == 1
    np.testing.assert_array_equal(second["b"], np.eye(2))
    assert not list((tmp_path / "c").glob("*.tmp"))


def test_damaged_entry_is_recomputed(tmp_path):
    cache = Cache(tmp_path)
    cache.store("step", "k" * 40, {"a": np.arange(3)})
    next(tmp_path.glob("step-*.npz")).write_bytes(b"garbage")
    assert cache.load("step", "k" * 40) is None


def test_disabled_cache_never_hits():
    cache = Cache(None)
    cache.store("s", "k", {"a": np.zeros(1)})
    assert cache.load("s", "k") is None

"""benchmarks/bench_common.py's CPU memory figure against hand-counted allocations."""
import sys

import torch

from conftest import REPO

sys.path.insert(0, str(REPO / "benchmarks"))
from bench_common import tensor_peak  # noqa: E402


def test_tensor_peak_counts_what_is_alive_at_once():
    kept = torch.ones(10_000)                          # exists before the call: neither it nor its views count

    def fn():
        a = torch.empty(1000, dtype=torch.float32)     # 4000 B
        b = a.view(10, 100) * 2                        # a view adds nothing; the product 4000 B: 8000 alive
        del a                                          # 4000
        c = torch.zeros(250, dtype=torch.float64)      # 6000
        c.add_(1)                                      # in place: nothing new
        del b                                          # 2000
        d = kept[:10].clone()                          # 2040
        return c, d, kept[5:]

    assert tensor_peak(fn) == 8000


def test_tensor_peak_sees_backward():
    w = torch.ones(256, 256, requires_grad=True)

    def fn():
        x = torch.ones(64, 256)                        # 64 KiB
        (x @ w).sum().backward()                       # the product (64 KiB) is freed after the sum, then the
                                                       # 256 KiB gradient of w, with x still alive

    assert 64 * 1024 + 256 * 1024 <= tensor_peak(fn) <= 64 * 1024 + 256 * 1024 + 64


def test_run_processor_steps_runs_the_named_part_of_the_queue():
    from types import SimpleNamespace
    from functools import partial

    from bench_common import run_processor_steps, step_names

    def crop(data_dict=None):
        return data_dict + ["crop"]

    def voxelize(data_dict=None):
        return data_dict + ["voxelize"]

    def mask(data_dict=None):
        return data_dict + ["mask"]

    processor = SimpleNamespace(data_processor_queue=[partial(crop), partial(voxelize), partial(mask)])
    assert step_names(processor) == ["crop", "voxelize", "mask"]
    assert run_processor_steps(processor, []) == ["crop", "voxelize", "mask"]
    assert run_processor_steps(processor, [], start="voxelize") == ["voxelize", "mask"]
    assert run_processor_steps(processor, [], stop_before="voxelize") == ["crop"]
    assert run_processor_steps(processor, [], start="voxelize", stop_before="mask") == ["voxelize"]
    try:
        run_processor_steps(processor, [], start="shuffle_points")
    except ValueError as err:
        assert "shuffle_points" in str(err)
    else:
        raise AssertionError("an unknown step name must fail")

"""Mixed precision: what runs in which dtype under `--use_amp`.

- CUDA: fp16 autocast with a GradScaler. CPU: bf16 autocast by default, or fp16 (CUDA's dtypes exactly) with
  a GradScaler; `OPTIMIZATION.AMP_DTYPE` picks (see `amp_settings`).
- spconv's fp16 kernels want channel counts that are multiples of 8, and the encoders' first layer reads the
  raw point features (5 for Waymo and nuScenes, 3 for xyz-only). Under AMP that one layer runs in fp32,
  outside autocast; every later layer has 16 or more channels and runs in the autocast dtype. The layer's
  forward is wrapped on the instance, so the module tree and the state_dict keys stay those of the stock
  encoder.
- The loss terms run in fp32, outside autocast, whatever the autocast dtype (`float32_outside_autocast`).
- A CPU without bf16 support in oneDNN (AVX2 only, no AVX512 / AMX) emulates bf16 many times slower than fp32:
  there `--use_amp` with AMP_DTYPE auto trains in fp32 and logs why (`training_amp`); AMP_DTYPE bfloat16 asks for
  the emulation anyway, with a warning.
"""
import functools

import torch

_DTYPES = {"float16": torch.float16, "bfloat16": torch.bfloat16}


def amp_settings(device_type, amp_dtype="auto"):
    """(autocast dtype, use a GradScaler) for `--use_amp` on this device: fp16 with a scaler on CUDA; on CPU
    bf16 without one, unless fp16 is asked for. `amp_dtype`: auto, float16 or bfloat16."""
    if amp_dtype == "auto":
        dtype = torch.float16 if device_type == "cuda" else torch.bfloat16
    else:
        dtype = _DTYPES[amp_dtype]
    return dtype, dtype == torch.float16


def cpu_has_fast_bf16():
    """Whether torch's CPU kernels (oneDNN) support bf16 on this CPU: AVX512 (BW, VL, DQ) or AMX; an AVX2-only CPU
    emulates it element by element."""
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def training_amp(device_type, amp_dtype="auto", fast_bf16=None):
    """(autocast dtype or None for fp32, use a GradScaler, a sentence for the log or None) of `--use_amp`.

    As `amp_settings`, except on a CPU without fast bf16 (`fast_bf16`, else `cpu_has_fast_bf16()`): AMP_DTYPE auto
    then trains in fp32, and bfloat16 keeps bf16 with a warning that it is emulated."""
    dtype, use_scaler = amp_settings(device_type, amp_dtype)
    if device_type != "cpu" or dtype != torch.bfloat16:
        return dtype, use_scaler, None
    fast = cpu_has_fast_bf16() if fast_bf16 is None else fast_bf16
    if fast:
        return dtype, use_scaler, None
    cpu = torch.backends.cpu.get_cpu_capability()
    if amp_dtype == "auto":
        return None, False, (f"--use_amp: training in fp32: this CPU ({cpu}) has no fast bf16 (AVX512 or AMX), and "
                             "emulated bf16 is many times slower than fp32 (docs/benchmarks.md); "
                             "--set OPTIMIZATION.AMP_DTYPE bfloat16 uses it anyway")
    return dtype, use_scaler, (f"--use_amp with AMP_DTYPE bfloat16: this CPU ({cpu}) has no fast bf16 (AVX512 or "
                               "AMX): emulated, many times slower than fp32")


def keep_input_layer_fp32(encoder):
    layer = encoder.conv_input
    if getattr(layer, "_bevmae_fp32", False):
        return encoder
    forward = layer.forward

    def fp32_forward(x):
        with torch.autocast(device_type=x.features.device.type, enabled=False):
            return forward(x.replace_feature(x.features.float()))

    layer.forward = fp32_forward
    layer._bevmae_fp32 = True
    return encoder


def _to_float32(value):
    if isinstance(value, torch.Tensor) and value.is_floating_point() and value.dtype != torch.float64:
        return value.float()
    return value


def float32_outside_autocast(fn):
    """Runs `fn` with autocast off and its low-precision floating tensor arguments cast to fp32 (float64 ones
    are left as they are)."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        device = next((v.device.type for v in (*args, *kwargs.values()) if isinstance(v, torch.Tensor)), "cpu")
        with torch.autocast(device_type=device, enabled=False):
            return fn(*map(_to_float32, args), **{k: _to_float32(v) for k, v in kwargs.items()})
    return wrapper

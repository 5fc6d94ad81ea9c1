"""Mixed precision for the stock encoders.

spconv's fp16 kernels want channel counts that are multiples of 8, and the encoders' first layer reads the raw
point features (5 for Waymo and nuScenes, 3 for xyz-only). Under AMP that one layer runs in fp32, outside
autocast; every later layer has 16 or more channels and runs in fp16. The layer's forward is wrapped on the
instance, so the module tree and the state_dict keys stay those of the stock encoder.
"""
import torch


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

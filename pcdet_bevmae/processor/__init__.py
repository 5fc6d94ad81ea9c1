from .bev_masking import bev_mae_masking, draw_bev_mask
from .data_processor import DataProcessor

__all__ = ["DataProcessor", "bev_mae_masking", "draw_bev_mask"]

"""The BEV picture a training run writes to TensorBoard every OPTIMIZATION.BEV_PICTURE_INTERVAL iterations.

Rank 0 only, from data already at hand: a forward hook keeps the batch_dict the model's own forward filled
(predictions included), so no extra forward, no random draw, no mode change and no collective is added.
"""
from contextlib import contextmanager

import torch

from ..checkpoints.weights import unwrap_model
from .bev_picture import MissingVizExtra, bev_layers, draw_bev, figure_rgb, require_matplotlib

TB_TAG = "train/bev_picture"


class TrainingPicture:
    def __init__(self, cfg, interval, logger, inches=8.0, dpi=100):
        self.cfg, self.interval, self.logger = cfg, int(interval), logger
        self.inches, self.dpi = inches, dpi
        self.enabled = self.interval > 0
        self._batch = None
        if self.enabled:
            try:
                require_matplotlib()
            except MissingVizExtra as err:
                logger.warning(f"no BEV pictures in TensorBoard: {err}")
                self.enabled = False

    def due(self, iteration):
        """`iteration` counts from 1: the iteration whose step is about to be taken."""
        return self.enabled and iteration % self.interval == 0

    @contextmanager
    def capture(self, model, iteration):
        """Around the model's forward: keeps the batch_dict it filled when `iteration` is due."""
        self._batch = None
        if not self.due(iteration):
            yield
            return
        inner = unwrap_model(model)   # DDP may hand the inner model a copy of the batch

        def keep(module, args, output):
            self._batch = args[0]

        handle = inner.register_forward_hook(keep)
        try:
            yield
        finally:
            handle.remove()

    def write(self, tb_log, iteration):
        batch, self._batch = self._batch, None
        if batch is None or tb_log is None:
            return False
        try:
            with torch.no_grad():
                layers = bev_layers(self.cfg, batch, index=0)
            frame = batch.get("frame_id", ["?"])[0]
            fig = draw_bev(layers, title=f"iteration {iteration}, frame {frame}", inches=self.inches,
                           dpi=self.dpi)
            image = figure_rgb(fig)
        except Exception as err:  # a picture never ends a run; said once, then no more pictures
            self.logger.warning(f"BEV picture at iteration {iteration} failed ({type(err).__name__}: {err}); "
                                "no more BEV pictures in this run")
            self.enabled = False
            return False
        tb_log.add_image(TB_TAG, image, iteration, dataformats="HWC")
        return True

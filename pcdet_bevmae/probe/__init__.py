"""A transfer check that runs on a laptop: probe a frozen encoder's BEV features with a small supervised head.

The encoder (VFE + backbone_3d + HeightCompression) is taken from a pre-training checkpoint or left at random
init, frozen, and run once per frame, masking and augmentation off. A two-layer conv head is trained on the cached
BEV maps to predict one CenterPoint-style center heatmap per class (plus a sub-cell offset); the peaks it predicts
on held-out frames are matched to the true box centers within 1 m and 2 m, giving a per-class average precision
and their mean, `probe_map`. Pre-trained and random encoders go through the same frames, seeds and head.

- `targets`: the Gaussian heatmap / offset targets on the BEV cells (geometry.BevCells)
- `metrics`: peak decoding and center-distance AP
- `box_iou`: BEV IoU of rotated boxes (x, y, l, w, heading)
- `features`: the encoder and its pass over a batch (`encoder_output`), probe datasets, labels and the BEV
  feature cache
- `head`: the probe head and its loss
- `run`: the frozen-encoder protocol and its table
- `cli`: `tools/probe.py`'s command line
- `stats`: means over seeds, their t-intervals and paired differences
- `errors`: `ProbeError`, what the probe raises when it cannot run as asked
- `finetune`: the fine-tuning probe (`--finetune`): the encoder trains with the head
- `study`: the label-efficiency sweep and the pre-training ablations built on it, their tables and picture
- `ablation_table`: the ablations' table against random init and the paper's comparisons, whose numbers are the
  data table `paper_ablations.csv`
- `report`: `--report`, one table from the JSON files of runs split over processes or run later (no torch), and
  the run files' writer
- `diagnose`: `--diagnose`, BatchNorm statistics and feature scale per class of a checkpoint's encoder
"""

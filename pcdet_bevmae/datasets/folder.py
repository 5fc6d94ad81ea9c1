"""A folder of raw scans (`.bin` float32 N×C or `.npy`), e.g. a fleet's unlabelled logs.

DATA_PATH holds the scans (searched recursively); POINT_FEATURE_ENCODING.src_feature_list names the C columns
of each file, in order.
"""
from .dataset import PretrainDataset
from .io import load_scan


class FolderDataset(PretrainDataset):
    def __init__(self, dataset_cfg, class_names, training=True, root_path=None, logger=None):
        super().__init__(dataset_cfg, class_names, training, root_path, logger)
        if not self.root_path.is_dir():
            raise FileNotFoundError(f"DATA_CONFIG.DATA_PATH {self.root_path} is not a directory of scans")
        suffixes = dataset_cfg.get("SUFFIXES", [".bin", ".npy"])
        self.files = sorted(p for p in self.root_path.rglob("*") if p.suffix in suffixes and p.is_file())
        interval = dataset_cfg.get("SAMPLED_INTERVAL", {}).get(self.mode, 1)
        self.files = self.files[::interval]
        if not self.files:
            raise FileNotFoundError(f"no {suffixes} scans under {self.root_path}")
        self.num_columns = len(dataset_cfg.POINT_FEATURE_ENCODING.src_feature_list)
        if logger is not None:
            logger.info(f"Folder dataset {self.root_path}: {len(self.files)} scans (every {interval}th, "
                        f"SAMPLED_INTERVAL), {self.num_columns} columns")

    def __len__(self):
        return len(self.files)

    def get_sample(self, index):
        path = self.files[index]
        return {"points": load_scan(path, self.num_columns), "frame_id": str(path.relative_to(self.root_path))}

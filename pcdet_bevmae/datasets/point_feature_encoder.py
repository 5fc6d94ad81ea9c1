"""OpenPCDet's absolute_coordinates_encoding: pick and order the used point columns."""
import numpy as np

from ..config import ConfigError


class PointFeatureEncoder:
    def __init__(self, config):
        if config.encoding_type != "absolute_coordinates_encoding":
            raise ConfigError(f"POINT_FEATURE_ENCODING.encoding_type {config.encoding_type!r}: only "
                             "absolute_coordinates_encoding is supported")
        self.used_feature_list = list(config.used_feature_list)
        self.src_feature_list = list(config.src_feature_list)
        if self.used_feature_list[:3] != ["x", "y", "z"]:
            raise ConfigError(f"POINT_FEATURE_ENCODING.used_feature_list {self.used_feature_list}: must start with "
                             "x, y, z")
        missing = [f for f in self.used_feature_list if f not in self.src_feature_list]
        if missing:
            raise ConfigError(f"POINT_FEATURE_ENCODING: used features {missing} are not in src_feature_list "
                              f"{self.src_feature_list}; for a folder of scans name the files' columns with "
                              "DATA_CONFIG.COLUMNS (e.g. x,y,z,intensity), which drops the used features they lack")
        self.columns = np.array([self.src_feature_list.index(f) for f in self.used_feature_list])

    @property
    def num_point_features(self):
        return len(self.used_feature_list)

    def forward(self, data_dict):
        data_dict["points"] = data_dict["points"][:, self.columns]
        data_dict["use_lead_xyz"] = True
        return data_dict

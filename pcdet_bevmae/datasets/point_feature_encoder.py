"""OpenPCDet's absolute_coordinates_encoding: pick and order the used point columns."""
import numpy as np

from ..schema import resolve


class PointFeatureEncoder:
    def __init__(self, config):
        config = resolve("point_feature_encoding", config)
        self.used_feature_list = list(config.used_feature_list)
        self.src_feature_list = list(config.src_feature_list)
        self.columns = np.array([self.src_feature_list.index(f) for f in self.used_feature_list])

    @property
    def num_point_features(self):
        return len(self.used_feature_list)

    def forward(self, data_dict):
        data_dict["points"] = data_dict["points"][:, self.columns]
        data_dict["use_lead_xyz"] = True
        return data_dict

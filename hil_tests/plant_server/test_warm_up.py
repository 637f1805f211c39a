"""The plant's realtime warm-up (plant_server/server.py warm_up) runs a session's start on a
throwaway twin: the real plant is untouched."""

import numpy as np

from hil_config.schema import Config
from protocol import Wire
from robot_model import RobotModel

from plant_server.core import Plant, PlantParams
from plant_server.server import warm_up as plant_warm_up


def test_the_plant_warm_up_leaves_the_plant_as_it_was():
    cfg = Config()
    puma = RobotModel.from_config(cfg.robot)
    plant = Plant(puma, PlantParams.from_config(cfg, puma))
    plant.reset(puma.pose(cfg.scenario.q0))
    q, v, t = plant.q.copy(), plant.v.copy(), plant.t_s
    plant_warm_up(cfg, plant, Wire.FRAMED)
    assert np.array_equal(plant.q, q) and np.array_equal(plant.v, v) and plant.t_s == t
    assert not plant.drives_enabled

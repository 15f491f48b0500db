"""The seven nuScenes tracking classes and the mapping from nuScenes category names."""

TRACKING_CLASSES: tuple[str, ...] = ("bicycle", "bus", "car", "motorcycle", "pedestrian", "trailer", "truck")

# nuScenes category name -> tracking class (as nuscenes.eval.detection.utils.category_to_detection_name,
# restricted to the tracking classes).
CATEGORY_TO_TRACKING_CLASS: dict[str, str] = {
    "vehicle.bicycle": "bicycle",
    "vehicle.bus.bendy": "bus",
    "vehicle.bus.rigid": "bus",
    "vehicle.car": "car",
    "vehicle.motorcycle": "motorcycle",
    "human.pedestrian.adult": "pedestrian",
    "human.pedestrian.child": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian",
    "human.pedestrian.police_officer": "pedestrian",
    "vehicle.trailer": "trailer",
    "vehicle.truck": "truck",
}

# Detection classes of the nuScenes detection challenge that are not tracked: ignored on input.
NON_TRACKING_DETECTION_CLASSES: tuple[str, ...] = ("barrier", "construction_vehicle", "traffic_cone")


def tracking_class_of_category(category_name: str) -> str | None:
    """The tracking class of a nuScenes category name, or None for categories that are not tracked."""
    return CATEGORY_TO_TRACKING_CLASS.get(category_name)

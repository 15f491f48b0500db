"""Official nuScenes tracking submission and evaluation through the nuscenes-devkit."""

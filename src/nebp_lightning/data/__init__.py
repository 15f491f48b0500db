"""Every file format of the project: nuScenes tables, detection and tracking JSON, BEV feature maps."""

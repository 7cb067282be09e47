"""CC-ISAC Task A: synthetic airspace, camera rendering, UAV detector, DeepSense 6G import, scene and camera nodes."""

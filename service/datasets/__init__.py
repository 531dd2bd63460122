"""Datasets and readers: KITTI-like folders, ROS bags, MRCLAM logs, the synthetic street and `fieldloc simulate`."""

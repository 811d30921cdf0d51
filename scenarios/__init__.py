"""PyBullet worlds for fedgrasp: the four scenarios, cameras, the gripper, demonstrations, datasets."""

"""Synthetic RGB-D rigs with known extrinsics and the sensor artefacts added to them."""

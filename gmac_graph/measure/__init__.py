"""What a pixel says: depth maps, local planes, band-passed images, keypoints, the association
of points between cameras, and the scores that need no ground truth."""

"""Files: the gmac-scene/1 reader and writer, and the calibration exports."""

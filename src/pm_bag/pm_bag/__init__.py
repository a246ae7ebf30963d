"""rosbag2 bags with MCAP storage, written and read without rosbag2_py, and the recorder and replay nodes."""

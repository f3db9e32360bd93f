"""Adapters to the systems users go on to: Qwen3-VL as the backbone, LeRobot's dataset format, and a
trained policy exported as LeRobot's files and acting interface."""

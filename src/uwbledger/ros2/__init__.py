"""uwbledger.ros2"""

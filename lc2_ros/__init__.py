"""lc2_ros: thin rclpy nodes over lc2_core (message -> numpy, one core call, -> message)."""

__all__: list[str] = []

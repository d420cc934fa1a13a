"""The log lines of ``vift_node`` that the processes watching it (demo, bench, tests) wait for; no rclpy here."""

NODE_READY = 'ready: subscribed, publishing odometry'  # vift_node's last start-up log line
FINAL_COUNTS = 'final counts: '  # vift_node's last log line, then JSON totals (published, drops, resets)

__all__ = ['FINAL_COUNTS', 'NODE_READY']

"""The running appliance: pipeline threads (pipeline), health and metrics over HTTP (metrics), the PLC
status words (status_words), systemd notification (sdnotify) and the supervisor that ties them together."""

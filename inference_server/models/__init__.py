"""The driving models the server hosts (training imports them to train)."""

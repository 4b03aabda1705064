"""The vehicle side: pose in, setpoints out; chosen by URL scheme (see base.py)."""

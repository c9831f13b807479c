"""The sensor side: sources, detection, tracking, resampling, and the coop-agent daemon."""

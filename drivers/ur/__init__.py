"""Universal Robots e-Series adapter: RTDE client, dashboard client, our URScript program."""

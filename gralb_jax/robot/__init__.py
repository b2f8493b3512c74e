"""Real-robot path: protocol, transports, the 10 Hz bridge, and a simulated millirobot."""

"""fusion: orientation filter, clock alignment, sensor-to-segment alignment, knee angle."""

"""plant_server: the simulated arm behind TCP port 50001."""

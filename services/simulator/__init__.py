"""The simulator service: the transport and main in service.py, the simulated robot in
simulation.py, its contact checker in contact.py, the tick's schedule and latency histograms in
timing.py, the ground-truth observations in observer.py, the configuration in config.py."""

"""Plants, the offline closed-loop simulator, the paper's experiment and the SITL MAVLink emulator."""

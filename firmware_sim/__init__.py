"""The car as the ground station sees it: firmware emulator, vehicle, floor sensor, overhead
camera and fault injection. Never imports ``groundstation`` and shares no code with it."""

"""The simulated device (digital twin): state and physics in twin.py, hardware faces in server.py."""

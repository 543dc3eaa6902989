"""The conditions: frozen text encoders and the music features."""

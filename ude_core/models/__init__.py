"""The networks (MQ, MATE, UTT with its discriminator, DMD), the diffusion schedule, their configs and bundles."""

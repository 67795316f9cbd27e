"""The robot agent: firmware emulation wired to Zenoh."""

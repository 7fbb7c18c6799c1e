"""Formation reference trajectories and the consensus formation control law. Pure: no I/O."""

# swarmd.control.config imports swarmd.config.base, whose package imports the schema, which
# imports swarmd.control.config: load the config package first so either import order works.
import swarmd.config  # noqa: F401

"""rcmact: RCM-ACT imitation learning for intraocular ring grasp-and-place."""

__version__ = "0.1.0"

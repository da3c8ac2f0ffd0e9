"""daif-mav: a MAVLink companion that flies through laggy links with delay-feedback active inference."""

__version__ = "0.1.0"

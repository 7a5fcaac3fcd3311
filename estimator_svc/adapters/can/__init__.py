"""CAN side of the service: end-to-end protection, units, signal mapping, receive and transmit.

Everything here is built from a cantools database and the service's
configuration; no message or signal name is hard-coded.
"""

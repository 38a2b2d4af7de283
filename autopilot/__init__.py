"""Flight software: controller core, 10 Hz loop, MAVLink links and Zenoh telemetry."""

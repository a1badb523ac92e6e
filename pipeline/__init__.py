"""ReflectDrive-2: the library every stage calls."""

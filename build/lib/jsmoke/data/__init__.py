"""The bundled scenes (scenes/*.toml) and meshes (meshes/), installed as `jsmoke.data`."""

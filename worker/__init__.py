"""The geometry side of Heatskin: readers, the skinning pipeline and writers."""

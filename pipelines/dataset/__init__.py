"""The dataset format: layout, writer, reader, validation, card and publishing."""

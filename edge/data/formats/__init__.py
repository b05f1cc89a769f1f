"""One module per recording format, each turning its files into `edge.data.recording.Recording`s."""

# The frame grabber in place of the ultrasound emulator: VideoCapture publishes the cropped B-mode
# region as mono8 "image" (frame_id "probe"), and an operator that takes an Image consumes it.
# On the rig, device is the grabber (an Epiphan DVI2USB: 0 or /dev/videoN, 800x600 at 30 fps) and the
# crop is where the scanner draws its image; the tests point device at a video file they wrote:
#   sonoflow run tests/flows/video-capture.yaml --set cam.device=/path/to/video.avi
flow: video-capture
namespace: video
operators:
  - id: cam
    use: operators.bridges.video:VideoCapture
    config:
      device: 0
      width: 800
      height: 600
      crop: {x: 8, y: 8, width: 256, height: 192}
      encoding: mono8
      frame_id: probe
  - id: echo
    use: tests.operators.bench:Echo
    inputs:
      image: cam/image
record: {path: "recordings/{flow}.mcap"}

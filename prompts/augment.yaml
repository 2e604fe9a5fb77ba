# Edit instructions for an instruction-following image editor (Qwen-Image-Edit), one per condition, and the
# negative prompt true classifier-free guidance pushes away from. The edit changes appearance only: the scene's
# geometry, lanes, road users and the camera's viewpoint must stay where they are, because the frame keeps its
# recorded trajectory. The file's digest is part of every cache key of an edit that reads it.
version: 1
negative: >-
  moved or missing vehicles, changed road layout, shifted lane markings, extra objects, changed camera angle,
  warped buildings, blurred geometry, text, watermark, cartoon style
conditions:
  rain:
    instruction: >-
      Turn this road scene into heavy rain under a thick grey overcast sky. Make the asphalt wet and dark with
      shallow puddles and soft reflections of the lights and cars, add falling rain streaks and a light haze that
      lowers visibility in the distance. Keep the camera viewpoint, the road's geometry and every lane marking, and
      leave every car, pedestrian, sign and building exactly where it is, with its shape and size unchanged.
  dusk:
    instruction: >-
      Turn this road scene into dusk just after sunset: a warm orange glow low in the sky fading to deep blue
      above, dimmer overall light and a darker road surface, with the headlights and tail lights of the vehicles
      switched on. Keep the camera viewpoint, the road layout and the lane markings, and keep every vehicle at
      exactly the same position, with the same shape, size, colour and orientation.

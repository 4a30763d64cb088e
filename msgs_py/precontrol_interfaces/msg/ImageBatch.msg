# The wrist-camera images of all the envs of one sim node at one step, in env order, so that the encoder
# gets a whole step in one message. Each image is a standard sensor_msgs/Image (rgb8).

std_msgs/Header header       # same header as the EnvStep of this step
uint64 sequence              # same sequence as the EnvStep of this step
sensor_msgs/Image[] images   # (num_envs,)

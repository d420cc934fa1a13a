"""KITTI -> rosbag2 conversion (`convert`), bag -> numpy (`reader`), topic and frame names (`topics`), compressed
images (`compressed`)."""
from vift_ros.bag.convert import ConversionError, ConversionOptions, ConversionSummary, convert_kitti
from vift_ros.bag.reader import BagData, BagMessage, BagReadError, iter_messages, read_bag, topic_infos
from vift_ros.bag.topics import FrameNames, TopicNames

__all__ = ['BagData', 'BagMessage', 'BagReadError', 'ConversionError', 'ConversionOptions', 'ConversionSummary',
           'FrameNames', 'TopicNames', 'convert_kitti', 'iter_messages', 'read_bag', 'topic_infos']

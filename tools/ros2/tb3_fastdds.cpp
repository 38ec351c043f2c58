// tb3_fastdds: the kinematic TurtleBot3 of tb3_emulator.c on eProsima Fast DDS (the default DDS of
// ROS 2 Humble and Jazzy, rmw_fastrtps_cpp), with the ROS types written by hand against Fast CDR:
// an independent implementation of both the DDS stack and the CDR encoding.
//
//   publishes  rt/scan (sensor_msgs/LaserScan: 360 beams over 0..2pi, 0 = no echo, best effort)
//              rt/odom (nav_msgs/Odometry, reliable) at 10 Hz, in a 6 x 6 m room
//   subscribes rt/cmd_vel (geometry_msgs/Twist, reliable) and integrates it
//
// Loopback only: the builtin transports are replaced by one UDPv4 transport restricted to
// 127.0.0.1, no multicast locators, initial peers on 127.0.0.1 (participant ids 0..15).
//
// usage: tb3_fastdds DOMAIN SECONDS   runs SECONDS or until SIGTERM / SIGINT, then prints one JSON
// line: commands received, nonzero ones, largest v, the last command, the final pose, the path.
#include <fastcdr/Cdr.h>
#include <fastcdr/FastBuffer.h>
#include <fastdds/dds/domain/DomainParticipant.hpp>
#include <fastdds/dds/domain/DomainParticipantFactory.hpp>
#include <fastdds/dds/publisher/DataWriter.hpp>
#include <fastdds/dds/publisher/Publisher.hpp>
#include <fastdds/dds/subscriber/DataReader.hpp>
#include <fastdds/dds/subscriber/SampleInfo.hpp>
#include <fastdds/dds/subscriber/Subscriber.hpp>
#include <fastdds/dds/topic/TopicDataType.hpp>
#include <fastdds/dds/topic/TypeSupport.hpp>
#include <fastdds/rtps/transport/UDPv4TransportDescriptor.h>
#include <fastrtps/utils/IPLocator.h>

#include <chrono>
#include <cmath>
#include <csignal>
#include <cstdio>
#include <cstdlib>
#include <memory>
#include <string>
#include <thread>
#include <vector>

using namespace eprosima::fastdds::dds;
using eprosima::fastcdr::Cdr;
using eprosima::fastcdr::FastBuffer;
using eprosima::fastrtps::rtps::InstanceHandle_t;
using eprosima::fastrtps::rtps::SerializedPayload_t;

struct Stamp { int32_t sec = 0; uint32_t nanosec = 0; };
struct Header { Stamp stamp; std::string frame_id; };
struct Twist { double lin[3] = {0, 0, 0}; double ang[3] = {0, 0, 0}; };
struct LaserScan {
  Header header;
  float angle_min = 0, angle_max = 0, angle_increment = 0, time_increment = 0, scan_time = 0, range_min = 0, range_max = 0;
  std::vector<float> ranges, intensities;
};
struct Odometry {
  Header header;
  std::string child_frame_id;
  double pos[3] = {0, 0, 0}, quat[4] = {0, 0, 0, 1}, pose_cov[36] = {0};
  Twist twist;
  double twist_cov[36] = {0};
};

static void put(Cdr &c, const Header &h) { c << h.stamp.sec << h.stamp.nanosec << h.frame_id; }
static void put(Cdr &c, const Twist &t) { c.serializeArray(t.lin, 3); c.serializeArray(t.ang, 3); }
static void put(Cdr &c, const LaserScan &s)
{
  put(c, s.header);
  c << s.angle_min << s.angle_max << s.angle_increment << s.time_increment << s.scan_time << s.range_min << s.range_max;
  c << s.ranges << s.intensities;
}
static void put(Cdr &c, const Odometry &o)
{
  put(c, o.header);
  c << o.child_frame_id;
  c.serializeArray(o.pos, 3);
  c.serializeArray(o.quat, 4);
  c.serializeArray(o.pose_cov, 36);
  put(c, o.twist);
  c.serializeArray(o.twist_cov, 36);
}
static void get(Cdr &c, Twist &t) { c.deserializeArray(t.lin, 3); c.deserializeArray(t.ang, 3); }

template <typename T>
class RosType : public TopicDataType {
public:
  explicit RosType(const char *name)
  {
    setName(name);
    m_typeSize = 16384;
    m_isGetKeyDefined = false;
  }
  bool serialize(void *data, SerializedPayload_t *payload) override
  {
    FastBuffer fb(reinterpret_cast<char *>(payload->data), payload->max_size);
    Cdr ser(fb, Cdr::DEFAULT_ENDIAN, Cdr::DDS_CDR);
    payload->encapsulation = ser.endianness() == Cdr::BIG_ENDIANNESS ? CDR_BE : CDR_LE;
    try {
      ser.serialize_encapsulation();
      put(ser, *static_cast<T *>(data));
    } catch (...) {
      return false;
    }
    payload->length = static_cast<uint32_t>(ser.getSerializedDataLength());
    return true;
  }
  bool deserialize(SerializedPayload_t *payload, void *data) override
  {
    FastBuffer fb(reinterpret_cast<char *>(payload->data), payload->length);
    Cdr des(fb, Cdr::DEFAULT_ENDIAN, Cdr::DDS_CDR);
    try {
      des.read_encapsulation();
      payload->encapsulation = des.endianness() == Cdr::BIG_ENDIANNESS ? CDR_BE : CDR_LE;
      read(des, *static_cast<T *>(data));
    } catch (...) {
      return false;
    }
    return true;
  }
  std::function<uint32_t()> getSerializedSizeProvider(void *) override { return []() { return 16384u; }; }
  void *createData() override { return new T(); }
  void deleteData(void *data) override { delete static_cast<T *>(data); }
  bool getKey(void *, InstanceHandle_t *, bool) override { return false; }

private:
  static void read(Cdr &c, Twist &t) { get(c, t); }
  template <typename U> static void read(Cdr &, U &) { throw std::runtime_error("write-only type"); }
};

static volatile std::sig_atomic_t stop_flag = 0;
static void on_signal(int) { stop_flag = 1; }

static double ray_to_wall(double x, double y, double a)
{
  const double half = 3.0;
  double c = std::cos(a), s = std::sin(a), t = 1e9;
  if (c > 1e-12) t = std::fmin(t, (half - x) / c);
  if (c < -1e-12) t = std::fmin(t, (-half - x) / c);
  if (s > 1e-12) t = std::fmin(t, (half - y) / s);
  if (s < -1e-12) t = std::fmin(t, (-half - y) / s);
  return t;
}

int main(int argc, char **argv)
{
  if (argc != 3) {
    std::fprintf(stderr, "usage: %s DOMAIN SECONDS\n", argv[0]);
    return 2;
  }
  int domain = std::atoi(argv[1]);
  double seconds = std::atof(argv[2]);

  DomainParticipantQos pq;
  pq.name("tb3_fastdds");
  pq.transport().use_builtin_transports = false;
  auto udp = std::make_shared<eprosima::fastdds::rtps::UDPv4TransportDescriptor>();
  udp->interfaceWhiteList.push_back("127.0.0.1");
  pq.transport().user_transports.push_back(udp);
  auto &bi = pq.wire_protocol().builtin;
  bi.metatrafficMulticastLocatorList.clear();
  bi.initialPeersList.clear();
  for (int pid = 0; pid < 16; pid++) {
    eprosima::fastrtps::rtps::Locator_t loc;
    eprosima::fastrtps::rtps::IPLocator::setIPv4(loc, 127, 0, 0, 1);
    loc.port = static_cast<uint32_t>(7400 + 250 * domain + 10 + 2 * pid);
    bi.initialPeersList.push_back(loc);
  }
  DomainParticipant *pp = DomainParticipantFactory::get_instance()->create_participant(domain, pq);
  if (!pp) {
    std::fprintf(stderr, "create_participant failed\n");
    return 1;
  }
  TypeSupport t_scan(new RosType<LaserScan>("sensor_msgs::msg::dds_::LaserScan_"));
  TypeSupport t_odom(new RosType<Odometry>("nav_msgs::msg::dds_::Odometry_"));
  TypeSupport t_twist(new RosType<Twist>("geometry_msgs::msg::dds_::Twist_"));
  t_scan.register_type(pp);
  t_odom.register_type(pp);
  t_twist.register_type(pp);
  Topic *scan_topic = pp->create_topic("rt/scan", t_scan.get_type_name(), TOPIC_QOS_DEFAULT);
  Topic *odom_topic = pp->create_topic("rt/odom", t_odom.get_type_name(), TOPIC_QOS_DEFAULT);
  Topic *cmd_topic = pp->create_topic("rt/cmd_vel", t_twist.get_type_name(), TOPIC_QOS_DEFAULT);
  Publisher *pub = pp->create_publisher(PUBLISHER_QOS_DEFAULT);
  Subscriber *sub = pp->create_subscriber(SUBSCRIBER_QOS_DEFAULT);
  DataWriterQos be = DATAWRITER_QOS_DEFAULT, rel = DATAWRITER_QOS_DEFAULT;
  be.reliability().kind = BEST_EFFORT_RELIABILITY_QOS;
  be.history().kind = KEEP_LAST_HISTORY_QOS;
  be.history().depth = 5;
  rel.reliability().kind = RELIABLE_RELIABILITY_QOS;
  rel.history().kind = KEEP_LAST_HISTORY_QOS;
  rel.history().depth = 10;
  DataReaderQos rq = DATAREADER_QOS_DEFAULT;
  rq.reliability().kind = RELIABLE_RELIABILITY_QOS;
  rq.history().kind = KEEP_LAST_HISTORY_QOS;
  rq.history().depth = 10;
  DataWriter *w_scan = pub->create_datawriter(scan_topic, be);
  DataWriter *w_odom = pub->create_datawriter(odom_topic, rel);
  DataReader *r_cmd = sub->create_datareader(cmd_topic, rq);
  if (!w_scan || !w_odom || !r_cmd) {
    std::fprintf(stderr, "entity creation failed\n");
    return 1;
  }
  std::signal(SIGTERM, on_signal);
  std::signal(SIGINT, on_signal);

  double x = 0, y = 0, th = 0, v = 0, w = 0, path = 0, vmax = 0;
  long ncmd = 0, nonzero = 0;
  int steps = static_cast<int>(seconds * 10.0);
  for (int k = 0; k < steps && !stop_flag; k++) {
    Twist tw;
    SampleInfo info;
    while (r_cmd->take_next_sample(&tw, &info) == ReturnCode_t::RETCODE_OK) {
      if (!info.valid_data) continue;
      ncmd++;
      v = tw.lin[0];
      w = tw.ang[2];
      if (v != 0.0 || w != 0.0) nonzero++;
      if (v > vmax) vmax = v;
    }
    double nx = x + 0.1 * v * std::cos(th + 0.05 * w), ny = y + 0.1 * v * std::sin(th + 0.05 * w);
    path += std::hypot(nx - x, ny - y);
    x = nx;
    y = ny;
    th = std::atan2(std::sin(th + 0.1 * w), std::cos(th + 0.1 * w));
    double t = 0.1 * k;
    Stamp st{static_cast<int32_t>(std::floor(t)), static_cast<uint32_t>(std::llround((t - std::floor(t)) * 1e9))};
    LaserScan scan;
    scan.header = {st, "base_scan"};
    scan.angle_min = 0.0f;
    scan.angle_max = static_cast<float>(2.0 * M_PI * 359 / 360);
    scan.angle_increment = static_cast<float>(2.0 * M_PI / 360);
    scan.scan_time = 0.1f;
    scan.range_min = 0.12f;
    scan.range_max = 3.5f;
    double lx = x - 0.032 * std::cos(th), ly = y - 0.032 * std::sin(th);
    for (int b = 0; b < 360; b++) {
      double d = ray_to_wall(lx, ly, th + b * (2.0 * M_PI / 360));
      scan.ranges.push_back(d > 3.5 ? 0.0f : static_cast<float>(d));
    }
    w_scan->write(&scan);
    Odometry od;
    od.header = {st, "odom"};
    od.child_frame_id = "base_footprint";
    od.pos[0] = x;
    od.pos[1] = y;
    od.quat[2] = std::sin(0.5 * th);
    od.quat[3] = std::cos(0.5 * th);
    od.twist.lin[0] = v;
    od.twist.ang[2] = w;
    w_odom->write(&od);
    std::this_thread::sleep_for(std::chrono::milliseconds(100));
  }
  std::printf("{\"cmd\": %ld, \"nonzero\": %ld, \"max_v\": %.6f, \"last\": [%.6f, %.6f], \"pose\": [%.6f, %.6f, %.6f], \"path\": %.6f}\n", ncmd,
              nonzero, vmax, v, w, x, y, th, path);
  std::fflush(stdout);
  pp->delete_contained_entities();
  DomainParticipantFactory::get_instance()->delete_participant(pp);
  return 0;
}

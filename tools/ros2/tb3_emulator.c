/* tb3_emulator: a kinematic TurtleBot3 with an LDS-01 in a 6 x 6 m room, on ROS 2 topics through
 * Cyclone DDS's C library (the DDS under ROS 2 Humble's rmw_cyclonedds_cpp), with types generated
 * by idlc from ros_msgs.idl. An independent peer for aslam's Python DDS stack:
 *
 *   publishes  rt/scan (sensor_msgs/LaserScan: 360 beams over 0..2pi, 0 = no echo, best effort)
 *              rt/odom (nav_msgs/Odometry, reliable) at 10 Hz
 *   subscribes rt/cmd_vel (geometry_msgs/Twist, reliable) and integrates it; counts rt/pose
 *              (geometry_msgs/PoseWithCovarianceStamped) and, with a reader created only at the end
 *              (a late joiner), takes the latched rt/map (nav_msgs/OccupancyGrid, transient local)
 *
 * usage: tb3_emulator DOMAIN SECONDS   (configuration from CYCLONEDDS_URI, as every Cyclone program)
 * runs SECONDS or until SIGTERM / SIGINT, then prints one JSON line: commands received, nonzero ones, largest v, the last command,
 * the final pose and the path length.
 */
#include <math.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "dds/dds.h"
#include "ros_msgs.h"

#define NBEAM 360
#define HALF 3.0 /* room half-width (m) */

static volatile sig_atomic_t stop = 0;
static void on_signal(int sig) { (void)sig; stop = 1; }

static double ray_to_wall(double x, double y, double a)
{
  double c = cos(a), s = sin(a), t = 1e9;
  if (c > 1e-12) t = fmin(t, (HALF - x) / c);
  if (c < -1e-12) t = fmin(t, (-HALF - x) / c);
  if (s > 1e-12) t = fmin(t, (HALF - y) / s);
  if (s < -1e-12) t = fmin(t, (-HALF - y) / s);
  return t;
}

int main(int argc, char **argv)
{
  if (argc != 3) {
    fprintf(stderr, "usage: %s DOMAIN SECONDS\n", argv[0]);
    return 2;
  }
  dds_domainid_t domain = (dds_domainid_t)atoi(argv[1]);
  double seconds = atof(argv[2]);
  dds_entity_t pp = dds_create_participant(domain, NULL, NULL);
  if (pp < 0) {
    fprintf(stderr, "dds_create_participant: %s\n", dds_strretcode(-pp));
    return 1;
  }
  dds_qos_t *be = dds_create_qos(), *rel = dds_create_qos();
  dds_qset_reliability(be, DDS_RELIABILITY_BEST_EFFORT, 0);
  dds_qset_history(be, DDS_HISTORY_KEEP_LAST, 5);
  dds_qset_reliability(rel, DDS_RELIABILITY_RELIABLE, DDS_MSECS(100));
  dds_qset_history(rel, DDS_HISTORY_KEEP_LAST, 10);
  dds_entity_t t_scan = dds_create_topic(pp, &sensor_msgs_msg_dds__LaserScan__desc, "rt/scan", NULL, NULL);
  dds_entity_t t_odom = dds_create_topic(pp, &nav_msgs_msg_dds__Odometry__desc, "rt/odom", NULL, NULL);
  dds_entity_t t_cmd = dds_create_topic(pp, &geometry_msgs_msg_dds__Twist__desc, "rt/cmd_vel", NULL, NULL);
  dds_entity_t w_scan = dds_create_writer(pp, t_scan, be, NULL);
  dds_entity_t w_odom = dds_create_writer(pp, t_odom, rel, NULL);
  dds_entity_t r_cmd = dds_create_reader(pp, t_cmd, rel, NULL);
  dds_entity_t t_pose = dds_create_topic(pp, &geometry_msgs_msg_dds__PoseWithCovarianceStamped__desc, "rt/pose", NULL, NULL);
  dds_entity_t r_pose = dds_create_reader(pp, t_pose, rel, NULL);
  dds_entity_t t_map = dds_create_topic(pp, &nav_msgs_msg_dds__OccupancyGrid__desc, "rt/map", NULL, NULL);
  dds_qos_t *latched = dds_create_qos();
  dds_qset_reliability(latched, DDS_RELIABILITY_RELIABLE, DDS_MSECS(100));
  dds_qset_durability(latched, DDS_DURABILITY_TRANSIENT_LOCAL);
  dds_qset_history(latched, DDS_HISTORY_KEEP_LAST, 1);
  if (t_scan < 0 || t_odom < 0 || t_cmd < 0 || w_scan < 0 || w_odom < 0 || r_cmd < 0 || t_pose < 0 || r_pose < 0 || t_map < 0) {
    fprintf(stderr, "entity creation failed\n");
    return 1;
  }

  float ranges[NBEAM];
  double x = 0.0, y = 0.0, th = 0.0, v = 0.0, w = 0.0, path = 0.0, vmax = 0.0;
  long ncmd = 0, nonzero = 0, npose = 0;
  double pose_x = 0.0, pose_cov_xx = 0.0;
  int steps = (int)(seconds * 10.0);
  signal(SIGTERM, on_signal);
  signal(SIGINT, on_signal);
  for (int k = 0; k < steps && !stop; k++) {
    /* newest command */
    geometry_msgs_msg_dds__Twist_ tw;
    void *samples[1] = {&tw};
    dds_sample_info_t info[1];
    while (dds_take(r_cmd, samples, info, 1, 1) > 0) {
      if (!info[0].valid_data) continue;
      ncmd++;
      v = tw.linear.x;
      w = tw.angular.z;
      if (v != 0.0 || w != 0.0) nonzero++;
      if (v > vmax) vmax = v;
    }
    geometry_msgs_msg_dds__PoseWithCovarianceStamped_ *ps = NULL;
    void *psamples[1] = {NULL};
    while (dds_take(r_pose, psamples, info, 1, 1) > 0) {
      ps = psamples[0];
      if (info[0].valid_data) {
        npose++;
        pose_x = ps->pose.pose.position.x;
        pose_cov_xx = ps->pose.covariance[0];
      }
      dds_return_loan(r_pose, psamples, 1);
      psamples[0] = NULL;
    }
    /* integrate 0.1 s */
    double nx = x + 0.1 * v * cos(th + 0.05 * w), ny = y + 0.1 * v * sin(th + 0.05 * w);
    path += hypot(nx - x, ny - y);
    x = nx;
    y = ny;
    th = atan2(sin(th + 0.1 * w), cos(th + 0.1 * w));
    double t = 0.1 * k;
    builtin_interfaces_msg_dds__Time_ stamp = {(int32_t)floor(t), (uint32_t)llround((t - floor(t)) * 1e9)};
    /* the LDS sits at x -0.032 in the base frame; 0 means no echo (beyond 3.5 m) */
    double lx = x - 0.032 * cos(th), ly = y - 0.032 * sin(th);
    for (int b = 0; b < NBEAM; b++) {
      double d = ray_to_wall(lx, ly, th + b * (2.0 * M_PI / NBEAM));
      ranges[b] = (d > 3.5) ? 0.0f : (float)d;
    }
    sensor_msgs_msg_dds__LaserScan_ scan;
    memset(&scan, 0, sizeof(scan));
    scan.header.stamp = stamp;
    scan.header.frame_id = "base_scan";
    scan.angle_min = 0.0f;
    scan.angle_max = (float)(2.0 * M_PI * (NBEAM - 1) / NBEAM);
    scan.angle_increment = (float)(2.0 * M_PI / NBEAM);
    scan.scan_time = 0.1f;
    scan.range_min = 0.12f;
    scan.range_max = 3.5f;
    scan.ranges._length = scan.ranges._maximum = NBEAM;
    scan.ranges._buffer = ranges;
    scan.ranges._release = false;
    dds_write(w_scan, &scan);
    nav_msgs_msg_dds__Odometry_ od;
    memset(&od, 0, sizeof(od));
    od.header.stamp = stamp;
    od.header.frame_id = "odom";
    od.child_frame_id = "base_footprint";
    od.pose.pose.position.x = x;
    od.pose.pose.position.y = y;
    od.pose.pose.orientation.z = sin(0.5 * th);
    od.pose.pose.orientation.w = cos(0.5 * th);
    od.twist.twist.linear.x = v;
    od.twist.twist.angular.z = w;
    dds_write(w_odom, &od);
    dds_sleepfor(DDS_MSECS(100));
  }
  /* a late-joining reader of the latched map: it gets the last one published */
  dds_entity_t r_map = dds_create_reader(pp, t_map, latched, NULL);
  long map_w = -1, map_h = -1, map_len = -1, map_known = 0;
  dds_sample_info_t minfo[1];
  for (int i = 0; i < 30 && map_len < 0; i++) {
    void *msamples[1] = {NULL};
    if (dds_take(r_map, msamples, minfo, 1, 1) > 0) {
      nav_msgs_msg_dds__OccupancyGrid_ *m = msamples[0];
      if (minfo[0].valid_data) {
        map_w = m->info.width;
        map_h = m->info.height;
        map_len = m->data._length;
        for (uint32_t c = 0; c < m->data._length; c++) map_known += (int8_t)m->data._buffer[c] >= 0;
      }
      dds_return_loan(r_map, msamples, 1);
    } else {
      dds_sleepfor(DDS_MSECS(100));
    }
  }
  printf("{\"cmd\": %ld, \"nonzero\": %ld, \"max_v\": %.6f, \"last\": [%.6f, %.6f], \"pose\": [%.6f, %.6f, %.6f], \"path\": %.6f, "
         "\"npose\": %ld, \"pose_x\": %.6f, \"pose_cov_xx\": %.9g, \"map\": [%ld, %ld, %ld, %ld]}\n",
         ncmd, nonzero, vmax, v, w, x, y, th, path, npose, pose_x, pose_cov_xx, map_w, map_h, map_len, map_known);
  fflush(stdout);
  dds_delete_qos(be);
  dds_delete_qos(rel);
  dds_delete_qos(latched);
  dds_delete(pp);
  return 0;
}

<?xml version="1.0" encoding="UTF-8"?>
<!--
  carry_follower's Fast DDS profile for nodes on one machine (Fast DDS 2.14,
  rmw_fastrtps_cpp).  Use it with

    export FASTRTPS_DEFAULT_PROFILES_FILE=<prefix>/share/carry_follower/dds/fastdds_loopback_udp.xml
    export ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT

  (rmw_fastrtps replaces the transports and peers of the profile by its own
  unless the range is SYSTEM_DEFAULT; Fast DDS 2.14 reads
  FASTRTPS_DEFAULT_PROFILES_FILE, not FASTDDS_DEFAULT_PROFILES_FILE).
  ROS_DOMAIN_ID keeps working: no port is fixed here, Fast DDS derives them
  from the domain.

  Why:
  * UDPv4 on 127.0.0.1 only, no shared-memory transport.  The first send
    to a new peer's shared-memory port runs a health check that can sleep
    ~1/3 s while holding the participant-wide send-resources mutex, and
    every publish() of that process (the controller's torque among them)
    waits for it: a process joining the graph stalled the others.
  * Discovery by unicast to 127.0.0.1 (participant ids 0-31 of the domain),
    no multicast.
  * 20 initial announcements 50 ms apart and a 0.5 s announcement period.
    The first announcement leaves before the participant's receivers are
    registered, so replies to it can be lost; the next announcement (3 s
    later by default) is then what makes processes find each other.
  * Writers send a heartbeat every 0.1 s, not 3 s: readers acknowledge
    (and ask for what they lost) only in answer to one, so a node that
    waits for its last message to be acknowledged (the controller's zero
    torque at shutdown) waited up to 3 s.
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>carry_follower_udp_loopback</transport_id>
        <type>UDPv4</type>
        <interfaceWhiteList>
          <address>127.0.0.1</address>
        </interfaceWhiteList>
        <maxInitialPeersRange>32</maxInitialPeersRange>
      </transport_descriptor>
    </transport_descriptors>

    <participant profile_name="carry_follower_loopback_udp"
                 is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>carry_follower_udp_loopback</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
        <defaultUnicastLocatorList>
          <locator>
            <udpv4>
              <address>127.0.0.1</address>
            </udpv4>
          </locator>
        </defaultUnicastLocatorList>
        <builtin>
          <discovery_config>
            <leaseDuration>
              <sec>5</sec>
            </leaseDuration>
            <leaseAnnouncement>
              <sec>0</sec>
              <nanosec>500000000</nanosec>
            </leaseAnnouncement>
            <initialAnnouncements>
              <count>20</count>
              <period>
                <sec>0</sec>
                <nanosec>50000000</nanosec>
              </period>
            </initialAnnouncements>
          </discovery_config>
          <metatrafficUnicastLocatorList>
            <locator>
              <udpv4>
                <address>127.0.0.1</address>
              </udpv4>
            </locator>
          </metatrafficUnicastLocatorList>
          <initialPeersList>
            <locator>
              <udpv4>
                <address>127.0.0.1</address>
              </udpv4>
            </locator>
          </initialPeersList>
        </builtin>
      </rtps>
    </participant>

    <data_writer profile_name="carry_follower_writer"
                 is_default_profile="true">
      <times>
        <heartbeatPeriod>
          <sec>0</sec>
          <nanosec>100000000</nanosec>
        </heartbeatPeriod>
      </times>
    </data_writer>
  </profiles>
</dds>

<!-- Label Studio labelling config for subtask boundaries of a bihil episode video (Put-Three-Balls-in-Drawer).
     frameRate must be the camera rate (100 Hz) so frame numbers map to camera frames. -->
<View>
  <Video name="video" value="$video" frameRate="100" timelineHeight="120"/>
  <TimelineLabels name="subtask" toName="video">
    <Label value="open the top drawer"/>
    <Label value="pick up the green ball"/>
    <Label value="put the green ball in the top drawer"/>
    <Label value="close the top drawer"/>
    <Label value="open the middle drawer"/>
    <Label value="pick up the red ball"/>
    <Label value="put the red ball in the middle drawer"/>
    <Label value="close the middle drawer"/>
    <Label value="open the bottom drawer"/>
    <Label value="pick up the white ball"/>
    <Label value="put the white ball in the bottom drawer"/>
    <Label value="close the bottom drawer"/>
  </TimelineLabels>
</View>
